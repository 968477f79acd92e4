"""Training pairs for the flow task, chosen by ``data.kind``.

- ``synthetic`` (the embedded default): pairs rendered on demand from ``(data.synthetic.seed, index)``;
  nothing is stored, and the held-out validation pairs use indices from :data:`VALIDATION_OFFSET` on,
  which training never reaches (training indices are ``0 .. data.samples - 1``);
- ``frames``: one's own footage, a folder of frames (``data.root``; every consecutive pair of a
  sequence is a sample, see :mod:`coteach.data.frames`);
- ``video``: consecutive frames of a video file (``data.root``), read with OpenCV.

Real frames are scaled so that they cover ``data.crop`` (keeping the aspect ratio), then cropped at a
random position drawn from the coordinator's per-step rng, so every peer gets the same crop.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

import cv2
import numpy as np

from coteach.data.synthetic import SyntheticConfig, SyntheticSample, make_sample
from coteach.runtime.config import ConfigError, field_with

VALIDATION_OFFSET = 10_000_000


@dataclass(frozen=True)
class DataConfig:
    kind: Literal["synthetic", "frames", "video"] = "synthetic"
    samples: int = field_with(10000, bounds=(1, VALIDATION_OFFSET), help="distinct synthetic training pairs")
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    root: Optional[str] = None
    crop: Optional[tuple[int, ...]] = None

    def validate(self) -> None:
        if self.kind == "synthetic":
            return
        if not self.root:
            raise ConfigError(f"data.root: kind {self.kind!r} needs data.root "
                              f"({'a folder of frames' if self.kind == 'frames' else 'a video file'})")
        if self.crop is None or len(self.crop) != 2 or min(self.crop) < 8:
            raise ConfigError(f"data.crop: kind {self.kind!r} needs the training size as [height, width], "
                              f"got {None if self.crop is None else list(self.crop)}")

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the training pairs."""
        if self.kind == "synthetic":
            return self.synthetic.height, self.synthetic.width
        assert self.crop is not None
        return int(self.crop[0]), int(self.crop[1])


def random_crop(img1: np.ndarray, img2: np.ndarray, size: tuple[int, int],
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Scale both frames to cover ``size`` (aspect kept; never below it), then crop both at one random spot."""
    h, w = size
    ih, iw = img1.shape[:2]
    scale = max(h / ih, w / iw, 1.0) if (ih < h or iw < w) else 1.0
    if scale != 1.0:
        nh, nw = max(h, round(ih * scale)), max(w, round(iw * scale))
        img1 = cv2.resize(img1, (nw, nh), interpolation=cv2.INTER_LINEAR)
        img2 = cv2.resize(img2, (nw, nh), interpolation=cv2.INTER_LINEAR)
        ih, iw = nh, nw
    y = int(rng.integers(0, ih - h + 1))
    x = int(rng.integers(0, iw - w + 1))
    return (np.ascontiguousarray(img1[y:y + h, x:x + w]), np.ascontiguousarray(img2[y:y + h, x:x + w]))


class TrainingPairs:
    """Indexable training pairs: ``training_pair(i, rng) -> (img1, img2)`` uint8 ``[H,W,3]``."""

    def __init__(self, cfg: DataConfig):
        self.cfg = cfg
        self.frames = None
        if cfg.kind == "frames":
            from coteach.data.frames import FrameFolder

            self.frames = FrameFolder(cfg.root)
        elif cfg.kind == "video":
            from coteach.data.frames import VideoFile

            self.frames = VideoFile(cfg.root)

    def __len__(self) -> int:
        return self.cfg.samples if self.frames is None else len(self.frames)

    def training_pair(self, index: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        if self.frames is None:
            s = make_sample(self.cfg.synthetic, index)
            return s.img1, s.img2
        sample = self.frames[index]
        return random_crop(sample.img1, sample.img2, self.cfg.size, rng)


def validation_samples(cfg: DataConfig, count: int) -> list[SyntheticSample]:
    """The fixed held-out synthetic pairs (with GT flow and occlusion)."""
    return [make_sample(cfg.synthetic, VALIDATION_OFFSET + i) for i in range(count)]
