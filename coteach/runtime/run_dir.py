"""A run folder: the resolved config, the run's identity, metrics and checkpoints.

    RUN/config.yaml      the resolved config (every default filled in); a resume reads it back
    RUN/run.json         run_id, task, config_hash, created
    RUN/metrics.jsonl    see coteach.runtime.metrics
    RUN/checkpoints/     see coteach.runtime.checkpoint
"""
from __future__ import annotations

import json
import os
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

from coteach.runtime.checkpoint import atomic_write


class RunDirError(RuntimeError):
    """A run folder is missing or not a coteach run; the message says how to fix it."""


@dataclass
class RunInfo:
    run_id: str
    task: str
    config_hash: str
    created: float


def default_run_dir(config_path: str | None, root: str = "runs") -> Path:
    stem = Path(config_path).stem if config_path else "run"
    return Path(root) / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


def create_run_dir(path: str | os.PathLike, config_yaml: str, task: str, config_hash: str) -> RunInfo:
    """Make (or reuse an empty) run folder and write its config and identity."""
    path = Path(path)
    if (path / "run.json").exists():
        raise RunDirError(f"{path}: already holds a run; continue it with --resume {path} or pick another --run-dir")
    path.mkdir(parents=True, exist_ok=True)
    info = RunInfo(uuid.uuid4().hex[:12], task, config_hash, time.time())
    atomic_write(path / "config.yaml", config_yaml.encode())
    atomic_write(path / "run.json", json.dumps(asdict(info), indent=2).encode())
    return info


def open_run_dir(path: str | os.PathLike) -> tuple[RunInfo, Path]:
    """An existing run folder's identity and the path of its resolved config."""
    path = Path(path)
    meta = path / "run.json"
    if not meta.exists():
        raise RunDirError(f"{path}: not a coteach run folder (no run.json); pass the folder that `coteach launch` printed")
    try:
        raw = json.loads(meta.read_text(encoding="utf-8"))
        info = RunInfo(str(raw["run_id"]), str(raw["task"]), str(raw["config_hash"]), float(raw["created"]))
    except (ValueError, KeyError, TypeError):
        raise RunDirError(f"{meta}: malformed run.json") from None
    return info, path / "config.yaml"
