"""A trained AMStereo from a checkpoint of a stereo run, for ``coteach infer``, ``eval`` and ``export``.

``ckpt`` is a run folder, a manifest or a peer file of a stereo run, found, checked and loaded by the
loading every task shares (coteach/tasks/trained.py); the model is rebuilt from the run's resolved
config (``RUN/config.yaml``). The package ships no default stereo weights yet: ``ckpt`` None is a
:class:`~coteach.runtime.checkpoint.CheckpointError` saying so and what to pass instead.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from coteach.runtime.checkpoint import CheckpointError
from coteach.tasks.stereo.model import AMStereo, StereoModelConfig
from coteach.tasks import trained as shared

TASK = "stereo"
NO_DEFAULT = ("no default stereo weights ship with coteach yet: pass --checkpoint RUN (a stereo run folder, "
              "manifest.json or peer .pt file) or a classical method, --method sgbm or --method bm")


@dataclass
class TrainedStereo:
    model: AMStereo
    model_cfg: StereoModelConfig
    run_dir: Path               # the folder whose config.yaml the model was rebuilt from
    run_id: str
    step: int
    peer: int
    data_size: tuple[int, int]  # (H, W) the run trained on
    data_config: object         # the run's StereoDataConfig (the held-out synthetic pairs)

    def describe(self) -> str:
        return f"{self.run_dir} step {self.step} peer {self.peer}"


def load_trained_stereo(ckpt: str | os.PathLike | None, peer: int | None = None,
                        device: str = "cpu") -> TrainedStereo:
    """Rebuild and load the AMStereo of ``ckpt`` (eval mode, on ``device``)."""
    if ckpt is None or str(ckpt) == "default":
        raise CheckpointError(NO_DEFAULT)
    loaded = shared.load_peer_state(ckpt, peer, TASK)
    cfg = loaded.config.task_config
    model = AMStereo(cfg.model)
    shared.fit_weights(model, loaded.state, "model", loaded.file, loaded.run_dir / "config.yaml")
    model.eval().to(torch.device(device))
    return TrainedStereo(model, cfg.model, loaded.run_dir, loaded.run_id, loaded.step, loaded.peer,
                         cfg.data.size, cfg.data)
