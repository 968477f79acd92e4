"""A disparity map as a colour image: the KITTI stereo devkit's colour ramp.

:func:`disparity_to_color` maps ``d / max_disparity`` (clipped to [0, 1]) piecewise linearly through
eight nodes, far (small disparity) to near: black, blue, red, magenta, green, cyan, yellow, white, each
segment as wide as its weight in :data:`NODES` (the devkit's ``disp_to_color``). Pixels that are not
valid (not finite, or ``valid`` False) are black.
"""
from __future__ import annotations

import numpy as np

#: (red, green, blue, weight of the segment that starts here), far to near
NODES = np.array([[0, 0, 0, 114], [0, 0, 1, 185], [1, 0, 0, 114], [1, 0, 1, 174],
                  [0, 1, 0, 114], [0, 1, 1, 185], [1, 1, 0, 114], [1, 1, 1, 0]], np.float64)


def disparity_to_color(disparity: np.ndarray, max_disparity: float | None = None,
                       valid: np.ndarray | None = None) -> np.ndarray:
    """uint8 RGB ``[H, W, 3]`` of ``disparity [H, W]`` (px); ``max_disparity`` (default: the largest valid
    value, at least 1) is drawn white."""
    d = np.asarray(disparity, np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity_to_color: expected [H, W], got {d.shape}")
    ok = np.isfinite(d) if valid is None else (np.asarray(valid, bool) & np.isfinite(d))
    if max_disparity is None:
        max_disparity = float(d[ok].max()) if ok.any() else 1.0
    x = np.clip(np.where(ok, d, 0.0) / max(float(max_disparity), 1e-6), 0.0, 1.0)
    weights = NODES[:-1, 3] / NODES[:-1, 3].sum()
    starts = np.concatenate([[0.0], np.cumsum(weights)[:-1]])
    seg = np.clip(np.searchsorted(starts, x.ravel(), side="right") - 1, 0, len(weights) - 1)
    t = ((x.ravel() - starts[seg]) / weights[seg])[:, None]
    rgb = NODES[seg, :3] * (1.0 - t) + NODES[seg + 1, :3] * t
    rgb = np.clip(rgb, 0.0, 1.0).reshape(*d.shape, 3)
    rgb[~ok] = 0.0
    return np.round(rgb * 255.0).astype(np.uint8)
