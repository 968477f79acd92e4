"""A trained AMFlow from a checkpoint, for ``coteach infer``, ``coteach eval`` and ``coteach export``.

``ckpt`` may be

- ``None`` or ``"default"``: the default weights shipped in the package (coteach/flow/default_model.py);

- a run folder (``RUN/``): its latest committed checkpoint (``RUN/checkpoints/latest.json``);
- a manifest (``RUN/checkpoints/step_N/manifest.json`` or ``RUN/checkpoints/latest.json``);
- a peer file (``RUN/checkpoints/step_N/peerK.pt``) next to its manifest: that peer, unless ``peer``
  says otherwise (which is then an error).

The model is rebuilt from the run's resolved config (``RUN/config.yaml``); the peer file is loaded
only after its sha256 matches the manifest (``weights_only`` loading, see coteach/runtime/checkpoint.py).
Every failure is a :class:`~coteach.runtime.checkpoint.CheckpointError` naming the file and the fix.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from coteach.flow.model import AMFlow, ModelConfig
from coteach.runtime.checkpoint import CheckpointError, Manifest, read_latest
from coteach.runtime.config import ConfigError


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


def _read_manifest(path: Path) -> Manifest:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the manifest ({exc.strerror})") from None
    return Manifest.from_json(text, str(path))


def _run_dir_of(manifest_path: Path) -> Path:
    """RUN for RUN/checkpoints/latest.json and RUN/checkpoints/step_N/manifest.json."""
    for parent in manifest_path.parents:
        if (parent / "config.yaml").is_file():
            return parent
    raise CheckpointError(f"{manifest_path}: no config.yaml above it (a checkpoint must stay inside its "
                          f"run folder, which holds the config the model is rebuilt from)")


def resolve_checkpoint(ckpt: str | os.PathLike, peer: int | None = None) -> tuple[Path, Manifest, int]:
    """(run folder, manifest, peer rank) of ``ckpt``; see the module docstring."""
    path = Path(ckpt)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint not found (pass a run folder, a manifest.json or a "
                              f"peer .pt file)")
    file_rank = None
    if path.is_dir():
        if (path / "manifest.json").is_file():          # a step folder
            manifest_path = path / "manifest.json"
            run_dir = _run_dir_of(manifest_path)
            manifest = _read_manifest(manifest_path)
        elif (path / "checkpoints").is_dir() or (path / "run.json").is_file():
            run_dir = path
            manifest = read_latest(path)
        else:
            raise CheckpointError(f"{path}: not a run folder (no run.json or checkpoints/) nor a checkpoint "
                                  f"folder (no manifest.json)")
    elif path.suffix == ".json":
        run_dir = _run_dir_of(path)
        manifest = _read_manifest(path)
    elif path.suffix == ".pt":
        manifest_path = path.parent / "manifest.json"
        if not manifest_path.is_file():
            raise CheckpointError(f"{path}: no manifest.json next to it (only files listed in a committed "
                                  f"manifest, with their sha256, are loaded)")
        manifest = _read_manifest(manifest_path)
        run_dir = _run_dir_of(manifest_path)
        entry = next((p for p in manifest.peers if p.file == path.name), None)
        if entry is None:
            raise CheckpointError(f"{path}: not listed in {manifest_path}")
        file_rank = entry.rank
    else:
        raise CheckpointError(f"{path}: not a checkpoint (expected a run folder, a .json manifest or a .pt file)")
    ranks = sorted(p.rank for p in manifest.peers)
    if file_rank is not None:
        if peer is not None and peer != file_rank:
            raise CheckpointError(f"{path} is peer {file_rank}'s file, but --peer {peer} was given")
        rank = file_rank
    else:
        rank = 0 if peer is None else peer
        if rank not in ranks:
            raise CheckpointError(f"--peer {rank}: the checkpoint of step {manifest.step} has peers "
                                  f"{', '.join(map(str, ranks))}")
    return run_dir, manifest, rank


def run_config(run_dir: Path):
    """The resolved config of a flow run folder (``run_dir/config.yaml``), as a CheckpointError if unusable."""
    from coteach.config import load_config  # late: coteach.config imports the task registry

    try:
        cfg = load_config(str(run_dir / "config.yaml"))
    except ConfigError as exc:
        raise CheckpointError(f"{run_dir / 'config.yaml'}: cannot rebuild the model ({exc})") from None
    if cfg.task != "flow":
        raise CheckpointError(f"{run_dir}: a {cfg.task!r} run; infer, eval and export need a flow run")
    return cfg


def build_model(model_cfg: ModelConfig, state: object, where: Path, config_path: Path) -> AMFlow:
    """An AMFlow of ``model_cfg`` holding ``state["model"]`` (CheckpointError naming ``where`` if it does not fit)."""
    weights = state.get("model") if isinstance(state, dict) else None
    if not isinstance(weights, dict):
        raise CheckpointError(f"{where}: no model weights in it (not a flow peer state)")
    model = AMFlow(model_cfg)
    try:
        model.load_state_dict(weights)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else first[0] if first else ""
        raise CheckpointError(f"{where}: does not fit the model of {config_path} ({detail[:200]})") from None
    return model.eval()


def load_trained(ckpt: str | os.PathLike | None, peer: int | None = None, device: str = "cpu") -> TrainedFlow:
    """Rebuild and load the AMFlow of ``ckpt`` (eval mode, on ``device``); None / "default": the shipped one."""
    if ckpt is None or str(ckpt) == "default":
        from coteach.flow.default_model import load_default

        if peer is not None:
            raise CheckpointError("--peer: the default weights hold a single network; give --checkpoint RUN too")
        return load_default(device)
    run_dir, manifest, rank = resolve_checkpoint(ckpt, peer)
    if manifest.task != "flow":
        raise CheckpointError(f"{ckpt}: a {manifest.task!r} checkpoint; infer and export need a flow run")
    cfg = run_config(run_dir)
    state = manifest.load_peer(run_dir, rank)
    model = build_model(cfg.task_config.model, state, manifest.peer_path(run_dir, rank), run_dir / "config.yaml")
    model.to(torch.device(device))
    return TrainedFlow(model, cfg.task_config.model, run_dir, manifest.run_id, manifest.step, rank,
                       tuple(cfg.task_config.data.size))
