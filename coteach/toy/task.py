"""Co-teaching for noisy labels (Han et al. 2018) on linear regression: a second, tiny task.

Each peer is a linear regressor. Its teaching map is a per-sample "suspicion" in [0,1]
(``1 - exp(-residual^2 / scale)``); a peer learns with weights ``1 - S(suspicion of its teacher)``, the
samples its teacher finds suspicious above R(T) are dropped. Samples are float32 features and
targets, a fraction of which carry corrupted labels. Runs in milliseconds per step.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import torch

from coteach.runtime.config import field_with
from coteach.runtime.run_config import RunConfig
from coteach.runtime.schedule import StepPlan
from coteach.runtime.task import Arrays, ArraySpec


@dataclass(frozen=True)
class ToyData:
    dim: int = field_with(8, bounds=(1, 4096))
    samples: int = field_with(256, bounds=(1, None))
    corrupt_fraction: float = field_with(0.3, bounds=(0.0, 1.0))
    seed: int = field_with(0, bounds=(0, None))
    step_sleep_s: float = field_with(0.0, bounds=(0.0, 10.0), help="simulated compute per step")
    ckpt_sleep_s: float = field_with(0.0, bounds=(0.0, 10.0),
                                     help="simulated checkpoint I/O (saving and loading a peer's state)")


@dataclass(frozen=True)
class ToyConfig:
    toy: ToyData = field(default_factory=ToyData)


class ToyPeer:
    def __init__(self, cfg: ToyData, seed: int, device: str = "cpu"):
        self.cfg = cfg
        gen = torch.Generator().manual_seed(seed)
        self.weight = torch.nn.Parameter(torch.randn(cfg.dim, generator=gen) * 0.1)
        self.optimizer = torch.optim.Adam([self.weight], lr=1e-2)
        self._pending: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def teach(self, batch: Arrays, theta: Arrays, plan: StepPlan) -> Arrays:
        if self.cfg.step_sleep_s:
            import time

            time.sleep(self.cfg.step_sleep_s)
        x = torch.from_numpy(batch["x"].copy())
        y = torch.from_numpy(batch["y"].copy())
        x = x + torch.from_numpy(theta["jitter"].copy())
        pred = x @ self.weight
        residual = (pred - y).detach()
        suspicion = 1.0 - torch.exp(-residual**2)
        suspicion = torch.where(suspicion > plan.R, torch.ones_like(suspicion), suspicion)
        self._pending = (x, y, pred)
        return {"suspicion": suspicion.to(torch.float16).numpy()}

    def learn(self, teacher_maps: Arrays, plan: StepPlan) -> dict[str, float]:
        assert self._pending is not None, "learn() before teach()"
        x, y, pred = self._pending
        self._pending = None
        keep = 1.0 - torch.from_numpy(teacher_maps["suspicion"].astype(np.float32))
        loss = ((pred - y) ** 2 * keep).sum() / keep.sum().clamp_min(1e-6)
        for g in self.optimizer.param_groups:
            g["lr"] = plan.lr
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return {"loss": float(loss.detach()), "kept": float(keep.mean())}

    def state_dict(self) -> dict[str, Any]:
        if self.cfg.ckpt_sleep_s:
            import time

            time.sleep(self.cfg.ckpt_sleep_s)
        return {"weight": self.weight.detach().clone(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if self.cfg.ckpt_sleep_s:
            import time

            time.sleep(self.cfg.ckpt_sleep_s)
        with torch.no_grad():
            self.weight.copy_(state["weight"])
        self.optimizer.load_state_dict(state["optimizer"])

    def load_weights(self, state: Mapping[str, Any]) -> None:
        with torch.no_grad():
            self.weight.copy_(state["weight"])


class ToyTask:
    name = "toy"

    def __init__(self, cfg: ToyConfig, run: RunConfig):
        self.cfg = cfg.toy
        rng = np.random.default_rng([self.cfg.seed, 99])
        n, d = self.cfg.samples, self.cfg.dim
        self.x = rng.standard_normal((n, d)).astype(np.float32)
        true_w = rng.standard_normal(d).astype(np.float32)
        self.y = (self.x @ true_w + 0.05 * rng.standard_normal(n)).astype(np.float32)
        bad = rng.random(n) < self.cfg.corrupt_fraction
        self.y[bad] = rng.standard_normal(int(bad.sum())).astype(np.float32) * 5.0

    def dataset_size(self) -> int:
        return self.cfg.samples

    def make_batch(self, indices: list[int], rng: np.random.Generator) -> Arrays:
        return {"x": self.x[indices], "y": self.y[indices]}

    def batch_spec(self, batch_size: int) -> dict[str, ArraySpec]:
        return {"x": ArraySpec("float32", (batch_size, self.cfg.dim)), "y": ArraySpec("float32", (batch_size,))}

    def draw_theta(self, rng: np.random.Generator, batch_size: int) -> Arrays:
        return {"jitter": (0.01 * rng.standard_normal((batch_size, self.cfg.dim))).astype(np.float32)}

    def theta_spec(self, batch_size: int) -> dict[str, ArraySpec]:
        return {"jitter": ArraySpec("float32", (batch_size, self.cfg.dim))}

    def exchange_spec(self, batch_size: int, plan: StepPlan) -> dict[str, ArraySpec]:
        return {"suspicion": ArraySpec("float16", (batch_size,), bounds=(0.0, 1.0))}

    def make_peer(self, rank: int, seed: int, device: str = "cpu") -> ToyPeer:
        return ToyPeer(self.cfg, seed, device)
