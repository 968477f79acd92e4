"""The default AMFlow shipped in the package, used by ``coteach infer`` / ``eval`` / ``export`` without
``--checkpoint``. It is one network of a co-teaching run of ``benchmarks/accuracy.py`` (``--ship``).

The folder :data:`DEFAULT_DIR` (``coteach/tasks/flow/default_weights/``) holds

- ``config.yaml``: the resolved config of the run that trained it (the model is rebuilt from it);
- ``weights.pt``: ``{"model": state_dict}`` of that network, loaded with ``weights_only=True``;
- ``recipe.json``: how it was made (the training command, run id, step, peer, the selection rule, its
  scores) and the sha256 of ``weights.pt``, checked before loading.

Nothing is downloaded: the files are package data (pyproject.toml).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch

from coteach.runtime.checkpoint import CheckpointError, Manifest, load_state, read_latest, save_state
from coteach.tasks.flow.trained_network import TrainedFlow, build_model, run_config

DEFAULT_DIR = Path(__file__).resolve().parent / "default_weights"


def read_recipe(folder: Path = DEFAULT_DIR) -> dict[str, Any]:
    path = folder / "recipe.json"
    if not path.is_file():
        raise CheckpointError(f"{folder}: no default weights in this install (expected {path.name}, "
                              f"config.yaml and weights.pt); pass --checkpoint RUN_DIR, or make them with "
                              f"benchmarks/accuracy.py --ship {folder}")
    try:
        recipe = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable ({exc})") from None
    if not isinstance(recipe, dict) or not isinstance(recipe.get("sha256"), str):
        raise CheckpointError(f"{path}: no sha256 of weights.pt in it (reinstall the package)")
    return recipe


def load_default(device: str = "cpu", folder: Path = DEFAULT_DIR) -> TrainedFlow:
    """The shipped network in eval mode on ``device`` (CheckpointError if missing or altered)."""
    recipe = read_recipe(folder)
    cfg = run_config(folder)
    state = load_state(folder / "weights.pt", recipe["sha256"])
    model = build_model(cfg.task_config.model, state, folder / "weights.pt", folder / "config.yaml")
    model.to(torch.device(device))
    return TrainedFlow(model, cfg.task_config.model, folder, str(recipe.get("run_id", "default")),
                       int(recipe.get("step", 0)), int(recipe.get("peer", 0)),
                       tuple(cfg.task_config.data.size), label="the default weights (coteach/tasks/flow/default_weights)")


def save_default(run_dir: str | Path, peer: int, target: str | Path, recipe: dict[str, Any],
                 manifest: Manifest | None = None, weights: dict[str, Any] | None = None) -> Path:
    """Write network ``peer`` of ``manifest`` (default: the latest checkpoint of ``run_dir``) to ``target``
    as default weights; ``weights``: a state dict to write instead of the checkpoint's (e.g. an average).

    The weights are stored as float32 model weights only (no optimiser state).
    """
    run_dir, target = Path(run_dir), Path(target)
    manifest = manifest or read_latest(run_dir)
    model = weights if weights is not None else manifest.load_peer(run_dir, peer)["model"]
    target.mkdir(parents=True, exist_ok=True)
    sha = save_state(target / "weights.pt", {"model": model})
    shutil.copyfile(run_dir / "config.yaml", target / "config.yaml")
    full = {**recipe, "run_id": manifest.run_id, "step": manifest.step, "peer": peer, "sha256": sha}
    (target / "recipe.json").write_text(json.dumps(full, indent=2) + "\n", encoding="utf-8")
    return target
