"""Consistent checkpoints: per-peer state files and a manifest committed last.

Layout of a run folder::

    RUN/checkpoints/step_00000100/peer0.pt, peer1.pt, ...   (each written tmp -> fsync -> rename)
    RUN/checkpoints/step_00000100/manifest.json            (written after every peer file is in)
    RUN/checkpoints/latest.json                            (a copy of the newest manifest)

A checkpoint at step ``s`` means ``s`` steps are done; a resumed run continues with step ``s``.
Only files listed in a manifest, with matching sha256, are ever loaded.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping

import torch


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or does not belong to this run; the message says which."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync, rename, fsync dir."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def step_dir(run_dir: str | os.PathLike, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}"


def save_state(path: str | os.PathLike, state: Mapping[str, Any]) -> str:
    """Serialise a peer state with torch.save, write it atomically, return its sha256."""
    buf = io.BytesIO()
    torch.save(dict(state), buf)
    data = buf.getvalue()
    atomic_write(path, data)
    return sha256_bytes(data)


def load_state(path: str | os.PathLike, sha256: str | None = None) -> dict[str, Any]:
    """Load a state file (tensors and plain data only: ``weights_only=True``), checking its hash."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: checkpoint file not found") from None
    if sha256 is not None and sha256_bytes(data) != sha256:
        raise CheckpointError(f"{path}: sha256 does not match the manifest (file corrupt or replaced)")
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any decoding failure means a bad file
        raise CheckpointError(f"{path}: not a coteach checkpoint ({type(exc).__name__})") from None


@dataclass
class PeerFile:
    rank: int
    file: str  # relative to the step folder
    sha256: str


@dataclass
class Manifest:
    run_id: str
    step: int
    task: str
    config_hash: str
    topology: str
    peers: list[PeerFile]

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @staticmethod
    def from_json(text: str, where: str) -> "Manifest":
        try:
            raw = json.loads(text)
            peers = [PeerFile(int(p["rank"]), str(p["file"]), str(p["sha256"])) for p in raw["peers"]]
            return Manifest(str(raw["run_id"]), int(raw["step"]), str(raw["task"]),
                            str(raw["config_hash"]), str(raw["topology"]), peers)
        except (ValueError, KeyError, TypeError) as exc:
            raise CheckpointError(f"{where}: malformed manifest ({exc})") from None

    def peer_path(self, run_dir: str | os.PathLike, rank: int) -> Path:
        for p in self.peers:
            if p.rank == rank:
                if "/" in p.file or p.file.startswith("."):
                    raise CheckpointError(f"manifest names an unsafe file {p.file!r}")
                return step_dir(run_dir, self.step) / p.file
        raise CheckpointError(f"manifest of step {self.step} has no peer {rank}")

    def load_peer(self, run_dir: str | os.PathLike, rank: int) -> dict[str, Any]:
        entry = next(p for p in self.peers if p.rank == rank)
        return load_state(self.peer_path(run_dir, rank), entry.sha256)


def commit_manifest(run_dir: str | os.PathLike, manifest: Manifest) -> Path:
    """Write the step's manifest, then ``latest.json``; call only after every peer file is written."""
    text = manifest.to_json().encode()
    path = step_dir(run_dir, manifest.step) / "manifest.json"
    atomic_write(path, text)
    atomic_write(Path(run_dir) / "checkpoints" / "latest.json", text)
    return path


def read_latest(run_dir: str | os.PathLike) -> Manifest:
    """The newest committed checkpoint of a run folder."""
    path = Path(run_dir) / "checkpoints" / "latest.json"
    if not path.exists():
        raise CheckpointError(f"{run_dir}: no committed checkpoint (expected {path})")
    return Manifest.from_json(path.read_text(encoding="utf-8"), str(path))
