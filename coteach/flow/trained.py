"""A trained AMFlow from a checkpoint, for ``coteach infer``, ``coteach eval`` and ``coteach export``.

``ckpt`` may be ``None`` or ``"default"``: the default weights shipped in the package
(coteach/flow/default_model.py); else a run folder, a manifest or a peer file of a flow run, found,
checked and loaded by the loading every task shares (coteach/tasks/trained.py). The model is rebuilt
from the run's resolved config (``RUN/config.yaml``). Every failure is a
:class:`~coteach.runtime.checkpoint.CheckpointError` naming the file and the fix.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from coteach.flow.model import AMFlow, ModelConfig
from coteach.runtime.checkpoint import CheckpointError
from coteach.tasks import trained as shared
from coteach.tasks.trained import resolve_checkpoint  # noqa: F401  (part of this module's interface)

TASK = "flow"


@dataclass
class TrainedFlow:
    model: AMFlow
    model_cfg: ModelConfig
    run_dir: Path               # the folder whose config.yaml the model was rebuilt from
    run_id: str
    step: int
    peer: int
    data_size: tuple[int, int]  # (H, W) the run trained on
    label: str = ""             # how to name it to a user (default: run folder, step and peer)

    def describe(self) -> str:
        return self.label or f"{self.run_dir} step {self.step} peer {self.peer}"


def run_config(run_dir: Path):
    """The resolved config of a flow run folder (``run_dir/config.yaml``), as a CheckpointError if unusable."""
    return shared.run_config(run_dir, TASK)


def build_model(model_cfg: ModelConfig, state: object, where: Path, config_path: Path) -> AMFlow:
    """An AMFlow of ``model_cfg`` holding ``state["model"]`` (CheckpointError naming ``where`` if it does not fit)."""
    model = AMFlow(model_cfg)
    shared.fit_weights(model, state, "model", where, config_path)
    return model.eval()


def load_trained(ckpt: str | os.PathLike | None, peer: int | None = None, device: str = "cpu") -> TrainedFlow:
    """Rebuild and load the AMFlow of ``ckpt`` (eval mode, on ``device``); None / "default": the shipped one."""
    if ckpt is None or str(ckpt) == "default":
        from coteach.flow.default_model import load_default

        if peer is not None:
            raise CheckpointError("--peer: the default weights hold a single network; give --checkpoint RUN too")
        return load_default(device)
    loaded = shared.load_peer_state(ckpt, peer, TASK)
    cfg = loaded.config
    model = build_model(cfg.task_config.model, loaded.state, loaded.file, loaded.run_dir / "config.yaml")
    model.to(torch.device(device))
    return TrainedFlow(model, cfg.task_config.model, loaded.run_dir, loaded.run_id, loaded.step, loaded.peer,
                       tuple(cfg.task_config.data.size))
