"""Default weights shipped in the package, for any task: one trained network and how it was made.

A task's default-weights folder (``coteach/tasks/<task>/default_weights/``) holds

- ``config.yaml``: the resolved config of the run that trained it (the network is rebuilt from it);
- ``weights.pt``: ``{"model": state_dict}`` of that network, float32, loaded with ``weights_only=True``;
- ``recipe.json``: how it was made (the training command, run id, step, peer, the selection rule, its
  scores) and the sha256 of ``weights.pt``, checked before loading.

``benchmarks/ship_default.py`` writes such a folder (:func:`save_default`); a task's ``load`` reads it
when no ``--checkpoint`` is given (:func:`read_default`). Nothing is downloaded: the files are package
data (pyproject.toml).
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from coteach.runtime.checkpoint import CheckpointError, Manifest, load_state, read_latest, save_state

if TYPE_CHECKING:
    from coteach.config import Config


@dataclass(frozen=True)
class DefaultWeights:
    """A default-weights folder, read and checked: its run's config, the model's state dict, its recipe."""

    folder: Path
    config: "Config"
    model: dict[str, Any]     # the state dict (``weights.pt``'s ``"model"``)
    recipe: dict[str, Any]

    @property
    def weights_file(self) -> Path:
        return self.folder / "weights.pt"


def read_recipe(folder: Path, missing: str = "") -> dict[str, Any]:
    """``folder/recipe.json`` (a CheckpointError if absent or without the weights' sha256).

    ``missing``: the message when the folder holds no default weights (default: name the files and
    ``--checkpoint``)."""
    path = folder / "recipe.json"
    if not path.is_file():
        raise CheckpointError(missing or (
            f"{folder}: no default weights in this install (expected {path.name}, config.yaml and weights.pt); "
            f"pass --checkpoint RUN_DIR, or make them with benchmarks/ship_default.py RUN --out {folder}"))
    try:
        recipe = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable ({exc})") from None
    if not isinstance(recipe, dict) or not isinstance(recipe.get("sha256"), str):
        raise CheckpointError(f"{path}: no sha256 of weights.pt in it (reinstall the package)")
    return recipe


def read_default(folder: Path, task: str, missing: str = "") -> DefaultWeights:
    """The default weights of ``task`` in ``folder``, sha256-checked (a CheckpointError naming the file)."""
    from coteach.tasks.trained import run_config  # late: the registry imports the tasks' modules

    recipe = read_recipe(folder, missing)
    cfg = run_config(folder, task)
    state = load_state(folder / "weights.pt", recipe["sha256"])
    model = state.get("model") if isinstance(state, dict) else None
    if not isinstance(model, dict):
        raise CheckpointError(f"{folder / 'weights.pt'}: no 'model' weights in it (reinstall the package)")
    return DefaultWeights(folder, cfg, model, recipe)


def save_default(run_dir: str | Path, peer: int, target: str | Path, recipe: dict[str, Any],
                 manifest: Manifest | None = None, weights: dict[str, Any] | None = None) -> Path:
    """Write network ``peer`` of ``manifest`` (default: the latest checkpoint of ``run_dir``) to ``target``
    as default weights; ``weights``: a state dict to write instead of the checkpoint's (e.g. an average).

    The weights are stored as model weights only (no optimiser state).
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
