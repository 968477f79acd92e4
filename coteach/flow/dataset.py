"""Training pairs for the flow task, chosen by ``data.kind`` (the embedded default: synthetic).

Synthetic pairs are rendered on demand from ``(data.synthetic.seed, index)``: nothing is stored, and
the held-out validation pairs use indices from :data:`VALIDATION_OFFSET` on, which training never
reaches (training indices are ``0 .. data.samples - 1``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from coteach.data.synthetic import SyntheticConfig, SyntheticSample, make_sample
from coteach.runtime.config import field_with

VALIDATION_OFFSET = 10_000_000


@dataclass(frozen=True)
class DataConfig:
    kind: Literal["synthetic"] = "synthetic"
    samples: int = field_with(10000, bounds=(1, VALIDATION_OFFSET), help="distinct training pairs")
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) of the training pairs."""
        return self.synthetic.height, self.synthetic.width


class TrainingPairs:
    """Indexable training pairs: ``training_pair(i, rng) -> (img1, img2)`` uint8 ``[H,W,3]``."""

    def __init__(self, cfg: DataConfig):
        self.cfg = cfg

    def __len__(self) -> int:
        return self.cfg.samples

    def training_pair(self, index: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        s = make_sample(self.cfg.synthetic, index)
        return s.img1, s.img2


def validation_samples(cfg: DataConfig, count: int) -> list[SyntheticSample]:
    """The fixed held-out synthetic pairs (with GT flow and occlusion)."""
    return [make_sample(cfg.synthetic, VALIDATION_OFFSET + i) for i in range(count)]
