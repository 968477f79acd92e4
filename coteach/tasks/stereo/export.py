"""Exporting a trained AMStereo: TorchScript and ONNX, as the flow task exports AMFlow.

The exported graph is a :class:`StereoExport`: ``(left, right)`` ``[B, 3, H, W]`` floats in [0, 1],
already padded to a multiple of ``2 ** len(model.channels)`` (:func:`coteach.tasks.flow.inference.pad_to_multiple`)
-> the left view's full-resolution disparity ``[B, 1, H, W]`` in pixels. AMStereo is built of AMFlow's
parts, so the tracing (one input shape per graph, the TorchScript shape check, the ONNX-friendly
correlation and CMM filter) is coteach/tasks/flow/export.py's, applied to this model's module as well.
"""
from __future__ import annotations

import os

import torch
from torch import Tensor, nn

from coteach.tasks.flow import export as flow_export
from coteach.tasks.flow import model as flow_model
from coteach.tasks.stereo import model as stereo_model
from coteach.tasks.stereo.model import AMStereo

MODULES = (flow_model, stereo_model)


class StereoExport(nn.Module):
    """``(left, right) [B,3,H,W]`` padded -> the left view's disparity ``[B,1,H,W]``."""

    def __init__(self, model: AMStereo):
        super().__init__()
        self.model = model

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        disps, _ = self.model(left, right, with_right=False)
        return disps[0]


def check_shape(model: AMStereo, height: int, width: int) -> None:
    m = model.cfg.multiple
    if height % m or width % m or height <= 0 or width <= 0:
        raise ValueError(f"export size {height}x{width}: height and width must be positive multiples of {m} "
                         f"(the model has {model.cfg.num_levels} levels); pad the views to it")


def export_torchscript(model: AMStereo, path: str | os.PathLike, batch: int, height: int, width: int,
                       meta: dict | None = None) -> torch.jit.ScriptModule:
    """Trace ``model`` for ``[batch, 3, height, width]`` views and save it to ``path``."""
    check_shape(model, height, width)
    model.eval()
    inputs = flow_export.example_inputs(batch, height, width, next(model.parameters()).device.type)
    info = dict(meta or {}, output_shape=[batch, 1, height, width],
                inputs="left, right: float32 [B,3,H,W] in [0,1], padded (replicate) to a multiple of "
                       f"{model.cfg.multiple}", output="the left view's disparity [B,1,H,W] in pixels")
    return flow_export.save_torchscript(StereoExport(model), path, inputs, info, MODULES)


def export_onnx(model: AMStereo, path: str | os.PathLike, batch: int, height: int, width: int,
                opset: int = 17) -> None:
    """Export ``model`` for ``[batch, 3, height, width]`` views as ONNX (opset >= 16)."""
    check_shape(model, height, width)
    model.eval()
    inputs = flow_export.example_inputs(batch, height, width, next(model.parameters()).device.type)
    flow_export.save_onnx(StereoExport(model), path, inputs, ["left", "right"], "disparity", opset, MODULES)
