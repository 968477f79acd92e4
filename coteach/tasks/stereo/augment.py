"""Stereo self-supervision (lambda2): a zoomed crop of both views, and what it teaches (DDFlow's idea).

A transform of a rectified pair must keep it rectified: the same crop of both views (the same rows and
the same columns), resized back to the pair's size by the same factor on both axes. Disparities then
scale by that factor and stay horizontal; no rotation, no vertical shift between the views, no flip
(a horizontal flip swaps the views).

theta (drawn by the coordinator, the same for every peer; only when ``schedule.lambda2_max > 0``)::

    box   f32 [B, 4]   per sample (x0, y0, w, h) as fractions of the pair's extent: the crop spans
                       columns x0 .. x0 + w and rows y0 .. y0 + h of ``[0, 1]`` (pixel centres,
                       ``align_corners=True``); w = h = 1 / zoom, zoom uniform in [1, ss_zoom_max]

The term, for each view (left shown; the right view mirrors it)::

    student  d*   = the network on the cropped pair
    target   T(d) = crop(d, box) / w          the network's own disparity on the full pair, no gradient
    new occlusion  = clip(0.5 - (x' - T(d)(x')), 0, 1)    the match left the cropped right view
    mask     O~   = clip(new occlusion - crop(O_teacher, box), 0, 1)
    L_ss = sum psi(|d* - T(d)|) O~ / sum O~      (at the loss resolution; flow's self_supervision_loss)

So the pixels the crop pushes out of the other view, which the photometric term cannot see, learn from
the network's estimate on the full pair, where the teacher says they were visible: the co-teaching
partner's occlusion map decides where the target is trusted, as for flow (docs/design.md section 3).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from coteach.runtime.task import ArraySpec


def theta_spec(batch_size: int) -> dict[str, ArraySpec]:
    """The wire spec of the stereo theta (module docstring); fractions in [0, 1]."""
    return {"box": ArraySpec("float32", (batch_size, 4), bounds=(0.0, 1.0))}


def draw_boxes(rng: np.random.Generator, batch_size: int, zoom_max: float) -> np.ndarray:
    """``box`` f32 ``[B, 4]``: a crop of ``1 / zoom`` of each extent, zoom uniform in ``[1, zoom_max]``,
    placed uniformly inside the pair."""
    zoom = rng.uniform(1.0, zoom_max, batch_size)
    size = 1.0 / zoom
    x0 = rng.uniform(0.0, 1.0, batch_size) * (1.0 - size)
    y0 = rng.uniform(0.0, 1.0, batch_size) * (1.0 - size)
    return np.stack([x0, y0, size, size], axis=1).astype(np.float32)


def crop(t: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """``t`` ``[B, C, H, W]`` cropped to ``box`` ``[B, 4]`` and resized back to ``H x W`` (bilinear).
    Values are not scaled: a disparity needs :func:`crop_disparity`."""
    b, _, h, w = t.shape
    box = box.to(t.device, t.dtype)
    xs = torch.linspace(0.0, 1.0, w, device=t.device, dtype=t.dtype)
    ys = torch.linspace(0.0, 1.0, h, device=t.device, dtype=t.dtype)
    gx = box[:, 0, None, None] + box[:, 2, None, None] * xs[None, None, :]     # [B, 1, W]
    gy = box[:, 1, None, None] + box[:, 3, None, None] * ys[None, :, None]     # [B, H, 1]
    grid = torch.stack([gx.expand(b, h, w), gy.expand(b, h, w)], dim=-1) * 2.0 - 1.0
    return F.grid_sample(t, grid, mode="bilinear", padding_mode="border", align_corners=True)


def crop_disparity(disparity: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """A disparity ``[B, 1, H, W]`` (px) of the full pair as the cropped pair's: cropped, x ``1 / w``."""
    return crop(disparity, box) / box[:, 2].to(disparity.device, disparity.dtype).view(-1, 1, 1, 1)


def out_of_view(disparity: torch.Tensor, view: str) -> torch.Tensor:
    """Soft share ``[B, 1, H, W]`` of each pixel whose match lies outside the other view: for the left
    view ``x - d < 0``, for the right view ``x + d > W - 1`` (0.5 exactly at the edge)."""
    w = disparity.shape[-1]
    x = torch.arange(w, device=disparity.device, dtype=disparity.dtype).view(1, 1, 1, w)
    beyond = disparity - x if view == "left" else x + disparity - (w - 1)
    return (0.5 + beyond).clamp(0.0, 1.0)


def self_supervision_mask(target: torch.Tensor, teacher_occlusion: torch.Tensor, box: torch.Tensor,
                          view: str) -> torch.Tensor:
    """``O~`` ``[B, 1, h, w]`` (module docstring) from the target disparity and the teacher's occlusion
    map of the full pair, both at the loss resolution."""
    return (out_of_view(target, view) - crop(teacher_occlusion, box)).clamp(0.0, 1.0)
