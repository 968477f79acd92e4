"""The AMFlow weights shipped in the package, by name, each a folder ``coteach/tasks/flow/weights/<name>/``
as coteach/tasks/default_weights.py describes (config.yaml, the networks, recipe.json with their sha256):

- ``general``, the default of ``coteach infer`` / ``eval`` / ``export`` / ``adapt`` without
  ``--checkpoint``: a co-teaching pair (network 0 unless ``--peer 1``) that learned from the real footage
  here mixed with synthetic pairs (configs/general_mixture.yaml, then configs/general.yaml twice, each
  network averaged over the second half of every round);
- ``kitti``: ``synthetic`` adapted to real KITTI driving frames (a pair);
- ``synthetic``: one network trained on synthetic renders only (configs/full_model.yaml), the default
  until the ``general`` pair replaced it; ``kitti_adapt`` and ``general_mixture`` start from it.

``--weights NAME`` picks one on the command line and ``init_from: NAME`` starts a fine-tune from one;
``coteach weights`` lists them with their recipes and measured figures.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from coteach.tasks.default_weights import read_default, save_default  # noqa: F401  (save_default: re-exported)
from coteach.tasks.default_weights import read_recipe as _read_recipe
from coteach.tasks.default_weights import shipped_folders
from coteach.tasks.flow.trained_network import TASK, TrainedFlow, build_model

WEIGHTS_ROOT = Path(__file__).resolve().parent / "weights"
DEFAULT_NAME = "general"
DEFAULT_DIR = WEIGHTS_ROOT / DEFAULT_NAME


def shipped() -> dict[str, Path]:
    """name -> folder of every shipped set of flow weights, the default first."""
    return shipped_folders(WEIGHTS_ROOT, DEFAULT_NAME)


def read_recipe(folder: Path = DEFAULT_DIR) -> dict[str, Any]:
    """The shipped weights' recipe.json (a CheckpointError if absent or without the weights' sha256)."""
    return _read_recipe(folder)


def load_default(device: str = "cpu", folder: Path = DEFAULT_DIR, network: int = 0) -> TrainedFlow:
    """Network ``network`` of the shipped weights in ``folder``, in eval mode on ``device``
    (CheckpointError if missing or altered)."""
    shipped_weights = read_default(folder, TASK, network=network)
    cfg, recipe = shipped_weights.config, shipped_weights.recipe
    model = build_model(cfg.task_config.model, {"model": shipped_weights.model}, shipped_weights.weights_file,
                        folder / "config.yaml")
    model.to(torch.device(device))
    label = ("the default weights" if folder.name == DEFAULT_NAME else f"the {folder.name} weights") + (
        f" network {network}" if network else "")
    return TrainedFlow(model, cfg.task_config.model, folder, str(recipe.get("run_id", "default")),
                       int(recipe.get("step", 0)), network, tuple(cfg.task_config.data.size),
                       label=f"{label} ({folder.name}: coteach/tasks/flow/weights/{folder.name})")
