"""Starting a run's networks from another run's trained ones (``init_from``): a fine-tuning stage.

``init_from`` names a run folder (its latest committed checkpoint) or a checkpoint manifest. Peer ``i``
starts from network ``i mod n`` of that checkpoint's ``n`` networks, weights only: the optimiser and
the schedule start afresh (ARFlow's and the paper's fine-tuning). Each file is checked against the
manifest's sha256 before it is loaded (``weights_only``), as on resume. Across hosts the path must exist
on every worker's host.

With ``init_new_parameters`` a stage may add modules (the flow task's finer output level, say): the
parameters ``init_from`` lacks keep this run's fresh initialisation, and the peer names them on stderr.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from coteach.runtime.checkpoint import CheckpointError, Manifest, read_latest
from coteach.runtime.task import TaskPeer


def _manifest(init_from: str) -> tuple[Path, Manifest]:
    path = Path(init_from)
    if path.is_file() and path.suffix == ".json":
        run_dir = path.parent.parent if path.name == "latest.json" else path.parent.parent.parent
        return run_dir, Manifest.from_json(path.read_text(encoding="utf-8"), str(path))
    if not path.is_dir():
        raise CheckpointError(f"init_from: {path} is not a run folder or a manifest.json (train that run "
                              f"first, or fix the path)")
    return path, read_latest(path)


def warm_start_state(init_from: str | os.PathLike, rank: int) -> dict[str, Any]:
    """The state of the network peer ``rank`` starts from (network ``rank mod n`` of the checkpoint)."""
    run_dir, manifest = _manifest(str(init_from))
    ranks = sorted(p.rank for p in manifest.peers)
    return manifest.load_peer(run_dir, ranks[rank % len(ranks)])


def warm_start(peer: TaskPeer, init_from: str | os.PathLike, rank: int, new_parameters: bool = False) -> None:
    """Load the weights (not the optimiser state) of ``init_from``'s network for ``rank`` into ``peer``;
    ``new_parameters``: those ``init_from`` lacks keep their fresh initialisation."""
    load = getattr(peer, "load_weights", None)
    if load is None:
        raise CheckpointError(f"init_from: this task's networks cannot start from a checkpoint "
                              f"({type(peer).__name__} has no load_weights)")
    try:
        if new_parameters:
            fresh = load(warm_start_state(init_from, rank), new_parameters=True) or []
            if fresh:
                print(f"coteach peer {rank}: {len(fresh)} parameters are new in this run and start fresh "
                      f"({', '.join(fresh[:6])}{', ...' if len(fresh) > 6 else ''})", file=sys.stderr, flush=True)
        else:
            load(warm_start_state(init_from, rank))
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"init_from {init_from}: its networks do not fit this run's "
                              f"({str(exc).strip().splitlines()[0][:200]})") from None
