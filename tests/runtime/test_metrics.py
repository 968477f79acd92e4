"""metrics.jsonl (coteach/runtime/metrics.py): strict JSON only, a number that is not finite written as null."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from coteach.runtime.metrics import MetricsLog, json_safe, step_record
from coteach.runtime.schedule import StepPlan


def strict(path: Path) -> list[dict]:
    """Every line of ``path`` read as strict JSON: NaN or Infinity fails the test."""
    def refuse(name: str) -> None:
        pytest.fail(f"{name} in {path.name}")
    return [json.loads(line, parse_constant=refuse) for line in path.read_text(encoding="utf-8").splitlines()]


def test_no_nan_or_infinity_ever_reaches_metrics_jsonl(tmp_path):
    nan, inf = float("nan"), float("inf")
    rec = step_record(StepPlan(3, 0, 0.5, 0.1, 1e-3), 1, {"loss": nan, "loss_ph": -inf, "ok": 0.25}, inf, extra=inf)
    assert (rec["step_time_s"], rec["loss"], rec["loss_ph"], rec["extra"], rec["ok"]) == (None, None, None, None, 0.25)
    log = MetricsLog(tmp_path)
    log.write([rec, {"step": 4, "peer": 0, "loss": nan, "nested": [inf, {"x": -inf}]}])  # any caller's record too
    log.close()
    path = tmp_path / "metrics.jsonl"
    assert strict(path)[1] == {"step": 4, "peer": 0, "loss": None, "nested": [None, {"x": None}]}
    with open(path, "a", encoding="utf-8") as fh:  # an older version's line
        fh.write('{"step": 5, "peer": 0, "loss": Infinity}\n')
    MetricsLog(tmp_path, resume_step=6).close()  # a resume rewrites the kept records: strictly too
    assert [(r["step"], r["loss"]) for r in strict(path)] == [(3, None), (4, None), (5, None)]
    assert json_safe((1.0, {"a": nan}, "nan", None)) == [1.0, {"a": None}, "nan", None]
