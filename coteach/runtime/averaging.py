"""A run's networks averaged over its checkpoints (stochastic weight averaging, Izmailov et al. 2018).

With small batches the weights wander between checkpoints, and so do the figures they reach (between
two checkpoints 25 steps apart, a flow network's dev error moved by up to 1.6x). The mean of a stretch of
one trajectory lies in the middle of that wandering. :func:`average_run` writes a run folder of its own,
a checkpoint of the last averaged step holding every peer's mean, that anything which reads a run folder
takes: ``init_from``, ``coteach infer/eval/export --checkpoint``, and ``coteach average`` again.

What is averaged: every entry of a peer's state that is a tensor or a flat mapping of tensors (a state
dict: the task's weights); floating tensors are averaged in float64 and cast back, others (counters) are taken
from the last step. Everything else (the optimiser's state) is left out, so an averaged run is a start
or a result, not a run to ``--resume``. Nothing here knows what the networks compute.
"""
from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from coteach.runtime.checkpoint import (CheckpointError, Manifest, PeerFile, commit_manifest, make_dirs,
                                        save_state, step_dir)
from coteach.runtime.run_dir import open_run_dir

AVERAGED_FILE = "averaged.json"


def committed_steps(run_dir: str | os.PathLike) -> list[int]:
    """The steps of a run folder with a manifest (each a complete checkpoint), in order."""
    root = Path(run_dir) / "checkpoints"
    steps = []
    for folder in root.glob("step_*"):
        if (folder / "manifest.json").is_file() and folder.name[5:].isdigit():
            steps.append(int(folder.name[5:]))
    return sorted(steps)


def _mean(tensors: list[Any], where: str) -> Any:
    """The mean of one entry's tensors (float64, cast back); a non-floating tensor is the last one's."""
    import torch

    last = tensors[-1]
    if any(not isinstance(t, torch.Tensor) or t.shape != last.shape for t in tensors):
        raise CheckpointError(f"the checkpoints do not hold the same networks ({where} differs between them)")
    if not last.is_floating_point():
        return last.clone()
    return (sum(t.double() for t in tensors) / len(tensors)).to(last.dtype)


def _is_weights(value: Any) -> bool:
    """A tensor, or a state dict (a non-empty flat mapping of tensors)."""
    import torch

    return isinstance(value, torch.Tensor) or (isinstance(value, Mapping) and bool(value) and all(
        isinstance(v, torch.Tensor) for v in value.values()))


def average_states(states: list[Mapping[str, Any]]) -> dict[str, Any]:
    """The mean of one network's peer states: each weights entry averaged tensor by tensor (module
    docstring); the other entries are left out."""
    if not states:
        raise CheckpointError("nothing to average: no checkpoint in the range")
    out: dict[str, Any] = {}
    for key, value in states[-1].items():
        if not _is_weights(value):
            continue
        if not isinstance(value, Mapping):
            out[key] = _mean([s.get(key) for s in states], key)
            continue
        entries = [s.get(key) if isinstance(s.get(key), Mapping) else {} for s in states]
        out[key] = {name: _mean([e.get(name) for e in entries], f"{key}.{name}") for name in value}
    if not out:
        raise CheckpointError("the checkpoints hold no weights to average (no tensor or state dict in a "
                              "peer's state)")
    return out


def average_run(run_dir: str | os.PathLike, out: str | os.PathLike, from_step: int = 0,
                to_step: int | None = None) -> dict[str, Any]:
    """Average every peer of ``run_dir`` over its checkpoints with ``from_step <= step <= to_step``
    (default: the last) into the new run folder ``out``; returns what ``out/averaged.json`` records."""
    run_dir, out = Path(run_dir), Path(out)
    info, _ = open_run_dir(run_dir)
    last = to_step if to_step is not None else max(committed_steps(run_dir), default=-1)
    steps = [s for s in committed_steps(run_dir) if from_step <= s <= last]
    if not steps:
        raise CheckpointError(f"{run_dir}: no checkpoint between steps {from_step} and {last} "
                              f"(its checkpoints: {committed_steps(run_dir)[:8] or 'none'})")
    if out.exists() and any(out.iterdir()):
        raise CheckpointError(f"{out}: exists and is not empty; name a new folder for the averaged run")
    manifests = [Manifest.from_json((step_dir(run_dir, s) / "manifest.json").read_text(encoding="utf-8"),
                                    str(step_dir(run_dir, s) / "manifest.json")) for s in steps]
    ranks = sorted(p.rank for p in manifests[-1].peers)
    for m in manifests:
        if sorted(p.rank for p in m.peers) != ranks:
            raise CheckpointError(f"{run_dir}: step {m.step} lists other peers than step {last}")
    make_dirs(step_dir(out, steps[-1]))
    for name in ("config.yaml", "run.json"):
        shutil.copyfile(run_dir / name, out / name)
    files = []
    for rank in ranks:
        mean = average_states([m.load_peer(run_dir, rank) for m in manifests])
        file = f"peer{rank}.pt"
        files.append(PeerFile(rank, file, save_state(step_dir(out, steps[-1]) / file, mean)))
    last_manifest = manifests[-1]
    commit_manifest(out, Manifest(info.run_id, steps[-1], last_manifest.task, last_manifest.config_hash,
                                  last_manifest.topology, files))
    record = {"source": str(run_dir), "steps": steps, "peers": ranks}
    (out / AVERAGED_FILE).write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    return record
