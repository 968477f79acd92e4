"""The data order and the per-step inputs, as pure functions of (seed, step).

The coordinator (or the local runtime) owns this: every step it builds one batch and one theta and
gives the identical arrays to every peer. Because the order is a function of ``(seed, epoch)`` and
each step's randomness of ``(seed, step)``, a resumed run replays exactly: nothing skipped, nothing
repeated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coteach.runtime.task import Arrays, Task

# Stream tags keep the random streams of different purposes independent.
_ORDER, _BATCH, _THETA = 1, 2, 3


def epoch_order(seed: int, epoch: int, size: int) -> np.ndarray:
    """A permutation of ``range(size)`` for ``epoch``."""
    return np.random.default_rng([seed, _ORDER, epoch]).permutation(size)


def batch_indices(seed: int, step: int, batch_size: int, epoch_size: int, size: int) -> list[int]:
    """Sample indices of global ``step``: consecutive slices of the shuffled order, wrapping per epoch.

    Each epoch of ``epoch_size`` steps walks its own permutation (repeated if the epoch needs more
    samples than the dataset holds).
    """
    epoch, within = divmod(step, epoch_size)
    order = epoch_order(seed, epoch, size)
    start = within * batch_size
    return [int(order[(start + i) % size]) for i in range(batch_size)]


@dataclass
class StepInputs:
    step: int
    batch: Arrays
    theta: Arrays


class StepSource:
    """Builds the batch and augmentation parameters of any step."""

    def __init__(self, task: Task, seed: int, batch_size: int, epoch_size: int):
        self.task = task
        self.seed = seed
        self.batch_size = batch_size
        self.epoch_size = epoch_size
        self.size = task.dataset_size()
        if self.size <= 0:
            raise ValueError("the task's dataset is empty")

    def inputs(self, step: int) -> StepInputs:
        idx = batch_indices(self.seed, step, self.batch_size, self.epoch_size, self.size)
        batch = self.task.make_batch(idx, np.random.default_rng([self.seed, _BATCH, step]))
        theta = self.task.draw_theta(np.random.default_rng([self.seed, _THETA, step]), self.batch_size)
        return StepInputs(step, batch, theta)
