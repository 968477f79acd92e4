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


def _check(tensor: Any, like: Any, where: str) -> None:
    import torch

    if not isinstance(tensor, torch.Tensor) or tensor.shape != like.shape:
        raise CheckpointError(f"the checkpoints do not hold the same networks ({where} differs between them)")


def _mean_of(total: Any, last: Any, count: int) -> Any:
    """A float64 sum's mean, cast back to the tensor's dtype; a non-floating tensor is the last one's."""
    return (total / count).to(last.dtype) if last.is_floating_point() else last.clone()


def _is_weights(value: Any) -> bool:
    """A tensor, or a state dict (a non-empty flat mapping of tensors)."""
    import torch

    return isinstance(value, torch.Tensor) or (isinstance(value, Mapping) and bool(value) and all(
        isinstance(v, torch.Tensor) for v in value.values()))


class _Loaded:
    """A peer's state, read from its checkpoint when asked for and not kept (one at a time in memory)."""

    def __init__(self, manifest: Manifest, run_dir: Path, rank: int):
        self.manifest, self.run_dir, self.rank = manifest, run_dir, rank

    def load(self) -> Mapping[str, Any]:
        return self.manifest.load_peer(self.run_dir, self.rank)


def average_states(states: list[Mapping[str, Any] | _Loaded]) -> dict[str, Any]:
    """The mean of one network's peer states (mappings, or checkpoints read one at a time): each weights
    entry averaged tensor by tensor in float64 (module docstring); the other entries are left out."""
    if not states:
        raise CheckpointError("nothing to average: no checkpoint in the range")
    last = states[-1].load() if isinstance(states[-1], _Loaded) else states[-1]
    sums: dict[tuple[str, str | None], Any] = {}
    for state in states:
        state = state.load() if isinstance(state, _Loaded) else state
        for key, value in last.items():
            if not _is_weights(value):
                continue
            other = state.get(key)
            names = [None] if not isinstance(value, Mapping) else list(value)
            for name in names:
                got = other if name is None else (other.get(name) if isinstance(other, Mapping) else None)
                ref = value if name is None else value[name]
                where = key if name is None else f"{key}.{name}"
                _check(got, ref, where)
                if ref.is_floating_point():
                    sums[(key, name)] = got.double() if (key, name) not in sums else sums[(key, name)] + got.double()
    out: dict[str, Any] = {}
    for key, value in last.items():
        if not _is_weights(value):
            continue
        if not isinstance(value, Mapping):
            out[key] = _mean_of(sums.get((key, None)), value, len(states))
        else:
            out[key] = {name: _mean_of(sums.get((key, name)), t, len(states)) for name, t in value.items()}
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
        raise CheckpointError(f"{run_dir}: no checkpoint from step {from_step} to {last} "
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
        mean = average_states([_Loaded(m, run_dir, rank) for m in manifests])
        file = f"peer{rank}.pt"
        files.append(PeerFile(rank, file, save_state(step_dir(out, steps[-1]) / file, mean)))
    last_manifest = manifests[-1]
    commit_manifest(out, Manifest(info.run_id, steps[-1], last_manifest.task, last_manifest.config_hash,
                                  last_manifest.topology, files))
    record = {"source": str(run_dir), "steps": steps, "peers": ranks}
    (out / AVERAGED_FILE).write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    return record
