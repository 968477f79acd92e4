"""A trained AMFlow held in memory: the network, its config and where it came from; rebuilt from a run's
resolved config and a state dict (the step both a checkpoint and the shipped default weights take).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from coteach.tasks.flow.model import AMFlow, ModelConfig
from coteach.tasks import trained as shared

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
