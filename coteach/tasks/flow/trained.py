"""A trained AMFlow from a checkpoint, for ``coteach infer``, ``coteach eval`` and ``coteach export``.

``ckpt`` may be ``None`` or ``"default"``: weights shipped in the package, ``weights`` by name (default
``general``; coteach/tasks/flow/default_model.py); else a run folder, a manifest or a peer file of a flow run, found,
checked and loaded by the loading every task shares (coteach/tasks/trained.py). The model is rebuilt
from the run's resolved config (``RUN/config.yaml``). Every failure is a
:class:`~coteach.runtime.checkpoint.CheckpointError` naming the file and the fix.
"""
from __future__ import annotations

import os

import torch

from coteach.tasks.default_weights import shipped_folder
from coteach.tasks.flow.default_model import DEFAULT_NAME, load_default, shipped
from coteach.tasks.flow.trained_network import TASK, TrainedFlow, build_model, run_config  # noqa: F401  (interface)
from coteach.runtime.checkpoint import CheckpointError
from coteach.tasks import trained as shared
from coteach.tasks.trained import resolve_checkpoint  # noqa: F401  (part of this module's interface)


def load_trained(ckpt: str | os.PathLike | None, peer: int | None = None, device: str = "cpu",
                 weights: str | None = None) -> TrainedFlow:
    """Rebuild and load the AMFlow of ``ckpt`` (eval mode, on ``device``); None / "default": network
    ``peer`` (default 0) of the shipped weights ``weights`` (default ``general``)."""
    if ckpt is None or str(ckpt) == "default":
        return load_default(device, shipped_folder(shipped(), weights or DEFAULT_NAME), peer or 0)
    if weights is not None:
        raise CheckpointError(f"--weights {weights} and --checkpoint {ckpt}: give one of them")
    loaded = shared.load_peer_state(ckpt, peer, TASK)
    cfg = loaded.config
    model = build_model(cfg.task_config.model, loaded.state, loaded.file, loaded.run_dir / "config.yaml")
    model.to(torch.device(device))
    return TrainedFlow(model, cfg.task_config.model, loaded.run_dir, loaded.run_id, loaded.step, loaded.peer,
                       tuple(cfg.task_config.data.size))
