"""The default AMFlow shipped in the package, used by ``coteach infer`` / ``eval`` / ``export`` without
``--checkpoint``: one network of a co-teaching run (configs/full_model.yaml), chosen and written by
``benchmarks/ship_default.py``.

:data:`DEFAULT_DIR` (``coteach/tasks/flow/default_weights/``) is a default-weights folder as every task
has (``config.yaml``, ``weights.pt``, ``recipe.json`` with the weights' sha256: coteach/tasks/default_weights.py).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from coteach.tasks.default_weights import read_default, save_default  # noqa: F401  (save_default: re-exported)
from coteach.tasks.default_weights import read_recipe as _read_recipe
from coteach.tasks.flow.trained_network import TASK, TrainedFlow, build_model

DEFAULT_DIR = Path(__file__).resolve().parent / "default_weights"


def read_recipe(folder: Path = DEFAULT_DIR) -> dict[str, Any]:
    """The shipped weights' recipe.json (a CheckpointError if absent or without the weights' sha256)."""
    return _read_recipe(folder)


def load_default(device: str = "cpu", folder: Path = DEFAULT_DIR) -> TrainedFlow:
    """The shipped network in eval mode on ``device`` (CheckpointError if missing or altered)."""
    shipped = read_default(folder, TASK)
    cfg, recipe = shipped.config, shipped.recipe
    model = build_model(cfg.task_config.model, {"model": shipped.model}, shipped.weights_file, folder / "config.yaml")
    model.to(torch.device(device))
    return TrainedFlow(model, cfg.task_config.model, folder, str(recipe.get("run_id", "default")),
                       int(recipe.get("step", 0)), int(recipe.get("peer", 0)),
                       tuple(cfg.task_config.data.size), label="the default weights (coteach/tasks/flow/default_weights)")
