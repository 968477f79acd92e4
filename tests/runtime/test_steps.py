"""The step loop both runtimes run (coteach/runtime/steps.py): its order of calls, checkpoint steps and stop."""
from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from pathlib import Path

from coteach.runtime import coordinator, local
from coteach.runtime.metrics import MetricsLog, read_metrics
from coteach.runtime.sampler import StepSource
from coteach.runtime.steps import PeerOutcome, run_steps
from tests.runtime.toy_helpers import toy_run, toy_task


@dataclass
class Progress:
    steps_done: int = 0
    final: list = field(default_factory=list)
    checkpoint: Path | None = None
    interrupted: bool = False


class Recorder:
    """A backend and an observer that log what the loop asks of them, and what the data source was asked."""

    def __init__(self, source: StepSource, stop_at: int | None = None):
        self.calls: list[tuple] = []
        self.stop_at = stop_at
        inner = source.inputs
        source.inputs = lambda step: (self.calls.append(("inputs", step)), inner(step))[1]

    def begin(self, plan, inputs):
        assert inputs.step == plan.step
        self.calls.append(("begin", plan.step))

    def complete(self, plan):
        self.calls.append(("complete", plan.step))
        return [PeerOutcome({"loss": float(plan.step + r)}, 0.5) for r in range(2)]

    def after_step(self, plan, records):
        self.calls.append(("after", plan.step, [r["loss"] for r in records]))

    def checkpoint(self, step):
        self.calls.append(("checkpoint", step))
        return Path(f"ckpt{step}")

    def on_step(self, plan, records):
        self.calls.append(("on_step", plan.step))

    def on_event(self, event):
        self.calls.append(("event", event.kind.name, event.step))

    def stop(self) -> bool:
        return self.stop_at is not None and any(c[:2] == ("complete", self.stop_at - 1) for c in self.calls)


def _loop(tmp_path, first, end, every, stop_at=None, prefetch=True):
    run = toy_run()
    source = StepSource(toy_task(run), run.seed, run.batch_size, run.schedule.epoch_size)
    rec = Recorder(source, stop_at)
    progress = Progress(steps_done=first)
    log = MetricsLog(tmp_path)
    try:
        run_steps(rec, source, run.schedule, first, end, checkpoint_every=every, log=log, observer=rec,
                  progress=progress, stop_requested=rec.stop, prefetch=prefetch)
    finally:
        log.close()
    return rec.calls, progress


def test_each_step_begins_before_the_next_inputs_are_prepared_and_checkpoints_fall_on_the_interval(tmp_path):
    calls, progress = _loop(tmp_path, 2, 7, every=2)
    steps = [c for c in calls if c[0] != "inputs"]
    assert steps == [
        ("begin", 2), ("complete", 2), ("on_step", 2), ("after", 2, [2.0, 3.0]),
        ("begin", 3), ("complete", 3), ("on_step", 3), ("after", 3, [3.0, 4.0]), ("checkpoint", 4),
        ("begin", 4), ("complete", 4), ("on_step", 4), ("after", 4, [4.0, 5.0]),
        ("begin", 5), ("complete", 5), ("on_step", 5), ("after", 5, [5.0, 6.0]), ("checkpoint", 6),
        ("begin", 6), ("complete", 6), ("on_step", 6), ("after", 6, [6.0, 7.0])]     # not at the end: the runtime's
    # step k + 1's inputs are asked for only after step k was handed out (a prefetch holds the GIL)
    for k in range(3, 7):
        assert calls.index(("inputs", k)) > calls.index(("begin", k - 1))
    assert ("inputs", 7) not in calls
    assert progress.steps_done == 7 and progress.checkpoint == Path("ckpt6") and not progress.interrupted
    assert [r["loss"] for r in progress.final] == [6.0, 7.0]
    recs = read_metrics(tmp_path / "metrics.jsonl")
    assert [(r["step"], r["peer"]) for r in recs] == [(s, p) for s in range(2, 7) for p in (0, 1)]
    assert all(r["step_time_s"] == 0.5 for r in recs)


def test_without_prefetch_each_step_s_inputs_are_made_when_it_starts(tmp_path):
    """The local runtime's order: step k's inputs after step k - 1 is complete, then step k."""
    calls, progress = _loop(tmp_path, 2, 5, every=0, prefetch=False)
    assert [c[:2] for c in calls if c[0] in ("inputs", "begin", "complete")] == [
        ("inputs", 2), ("begin", 2), ("complete", 2), ("inputs", 3), ("begin", 3), ("complete", 3),
        ("inputs", 4), ("begin", 4), ("complete", 4)]
    assert progress.steps_done == 5


def test_a_stop_request_ends_the_loop_before_the_next_step(tmp_path):
    calls, progress = _loop(tmp_path, 0, 10, every=0, stop_at=3)
    assert ("complete", 2) in calls and ("begin", 3) not in calls
    assert ("event", "INTERRUPTED", 3) in calls and progress.interrupted and progress.steps_done == 3


def test_both_runtimes_run_this_loop():
    """Neither runtime keeps a loop of its own: each hands run_steps its backend."""
    for module, method in ((local.LocalRuntime, "train"), (coordinator.Coordinator, "_steps")):
        body = inspect.getsource(getattr(module, method))
        assert "run_steps(" in body and "for step in range" not in body, module
