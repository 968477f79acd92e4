"""``metrics.jsonl``: one JSON object per peer per step, the same from every runtime.

Keys: ``step``, ``epoch``, ``peer``, ``R``, ``lambda2``, ``lr``, ``step_time_s``, and every scalar the
task's ``learn`` returned (``loss``, ``loss_ph``, ``loss_sm``, ``loss_ss``, statistics...).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

from coteach.runtime.schedule import StepPlan


def step_record(plan: StepPlan, peer: int, scalars: Mapping[str, float], step_time_s: float,
                **extra: float) -> dict[str, Any]:
    rec: dict[str, Any] = {"step": plan.step, "epoch": plan.epoch, "peer": peer,
                           "R": plan.R, "lambda2": plan.lambda2, "lr": plan.lr,
                           "step_time_s": round(step_time_s, 6)}
    for k, v in scalars.items():
        rec[k] = float(v) if math.isfinite(float(v)) else None
    rec.update(extra)
    return rec


class MetricsLog:
    """Appends records to ``RUN/metrics.jsonl``; on resume keeps only records before the resume step."""

    def __init__(self, run_dir: str | os.PathLike, resume_step: int | None = None):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_step is not None and self.path.exists():
            kept = [r for r in read_metrics(self.path) if r["step"] < resume_step]
            self.path.write_text("".join(json.dumps(r) + "\n" for r in kept), encoding="utf-8")
        elif resume_step is None:
            self.path.write_text("", encoding="utf-8")
        self._fh = open(self.path, "a", encoding="utf-8")

    def write(self, records: Iterable[Mapping[str, Any]]) -> None:
        for r in records:
            self._fh.write(json.dumps(r) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def read_metrics(path: str | os.PathLike) -> list[dict[str, Any]]:
    out = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if line:
                out.append(json.loads(line))
    return out
