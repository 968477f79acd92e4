"""Flow as colour: the Middlebury colour wheel (Baker et al., "A Database and Evaluation Methodology
for Optical Flow", IJCV 2011; the ``flowToColor`` of the Middlebury code).

Hue is the direction of the flow, saturation its magnitude relative to ``max_flow`` (by default the
largest magnitude in the image): white is no motion, right is red, down is (yellow-)green... as in
the Middlebury and KITTI figures. Magnitudes above ``max_flow`` are drawn darker (x 0.75); unknown
flow (NaN, or ``|u|, |v| > 1e9`` as the Middlebury code marks it) is black.
"""
from __future__ import annotations

import numpy as np

UNKNOWN_FLOW = 1e9


def color_wheel() -> np.ndarray:
    """The 55 colours of the wheel, ``[55, 3]`` RGB in 0..255 (RY 15, YG 6, GC 4, CB 11, BM 13, MR 6)."""
    segments = [(15, 0, 1, True), (6, 1, 0, False), (4, 1, 2, True),
                (11, 2, 1, False), (13, 2, 0, True), (6, 0, 2, False)]  # (n, full channel, ramp channel, up?)
    rows = []
    for n, full, ramp, up in segments:
        seg = np.zeros((n, 3))
        seg[:, full] = 255
        r = np.floor(255 * np.arange(n) / n)
        seg[:, ramp] = r if up else 255 - r
        rows.append(seg)
    return np.concatenate(rows)


def flow_to_color(flow: np.ndarray, max_flow: float | None = None) -> np.ndarray:
    """``flow [H, W, 2]`` (pixels, channel 0 = u) -> ``[H, W, 3]`` uint8 RGB."""
    flow = np.asarray(flow, dtype=np.float64)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow_to_color: expected a [H, W, 2] flow, got {flow.shape}")
    u, v = flow[..., 0].copy(), flow[..., 1].copy()
    unknown = ~np.isfinite(u) | ~np.isfinite(v) | (np.abs(u) > UNKNOWN_FLOW) | (np.abs(v) > UNKNOWN_FLOW)
    u[unknown] = 0.0
    v[unknown] = 0.0
    rad = np.sqrt(u * u + v * v)
    if max_flow is None or max_flow <= 0:
        max_flow = float(rad.max()) if rad.size else 0.0
    scale = 1.0 / (max_flow + np.finfo(np.float64).eps) if max_flow > 0 else 0.0
    u, v, rad = u * scale, v * scale, rad * scale

    wheel = color_wheel()
    ncols = len(wheel)
    angle = np.arctan2(-v, -u) / np.pi               # -1..1
    fk = (angle + 1) / 2 * (ncols - 1)               # 0..ncols-1
    k0 = np.floor(fk).astype(np.int64)
    k1 = (k0 + 1) % ncols
    f = (fk - k0)[..., None]
    col = ((1 - f) * wheel[k0] + f * wheel[k1]) / 255.0
    inside = (rad <= 1)[..., None]
    col = np.where(inside, 1 - rad[..., None] * (1 - col), col * 0.75)
    out = np.floor(255 * col).astype(np.uint8)
    out[unknown] = 0
    return out
