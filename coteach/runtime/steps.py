"""The step loop: Algorithm 1's outer loop, one implementation for the in-process and the distributed runtime.

::

    for step in first .. end - 1:
        stop requested?                      -> the run is interrupted (a checkpoint follows)
        plan   = plan_step(schedule, step)   # R(T), lambda2, lr
        inputs = source.inputs(step)         # prefetched by one background thread
        backend.begin(plan, inputs)          # the identical batch + theta reach every peer
        (the next step's inputs are prepared from here on)
        outcomes = backend.complete(plan)    # teach, route the maps, learn: per peer its scalars
        records  -> metrics.jsonl, the observer, backend.after_step (telemetry)
        every checkpoint_every steps (not the last) -> backend.checkpoint(step + 1)

What differs between the runtimes is the :class:`StepBackend` only: :class:`~coteach.runtime.local.LocalRuntime`
calls every :class:`~coteach.runtime.task.TaskPeer`'s ``teach`` and ``learn`` in this process and routes the
maps itself; the :class:`~coteach.runtime.coordinator.Coordinator` broadcasts STEP, collects MAPS, relays
TEACH and collects DONE (docs/design.md section 4). Because both run this loop, the order of the data, the
schedule, the records and the checkpoint steps are the same code, which is what makes the distributed
runtime equal the local one step for step.
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

from coteach.runtime.checkpoint import committed_step, step_dir
from coteach.runtime.events import EventKind, RunEvent
from coteach.runtime.metrics import MetricsLog, step_record
from coteach.runtime.sampler import StepInputs, StepSource
from coteach.runtime.schedule import ScheduleConfig, StepPlan, plan_step


@dataclass(frozen=True)
class PeerOutcome:
    """What one peer reported for a step: its scalars (losses, statistics) and its compute time."""

    scalars: dict[str, float]
    compute_s: float


class StepBackend(Protocol):
    """How a step is carried out: the runtime-specific half of the step loop."""

    def begin(self, plan: StepPlan, inputs: StepInputs) -> None:
        """Hand the step's plan, batch and theta to every peer (for the coordinator: broadcast STEP)."""

    def complete(self, plan: StepPlan) -> Sequence[PeerOutcome]:
        """Run or await the rest of the step (teach, route, learn); the outcomes by rank."""

    def after_step(self, plan: StepPlan, records: Sequence[dict]) -> None:
        """Anything after the records are logged (the coordinator publishes telemetry)."""

    def checkpoint(self, step: int) -> Path | None:
        """Commit a checkpoint of ``step`` (or nothing: a committed step is not rewritten, see :func:`newest_commit`); its manifest."""


class StepLoopObserver(Protocol):
    def on_step(self, plan: StepPlan, records: Sequence[dict]) -> None: ...
    def on_event(self, event: RunEvent) -> None: ...


class StepProgress(Protocol):
    """Where the loop got to (the runtimes pass their :class:`~coteach.runtime.local.RunResult`)."""

    steps_done: int
    final: list
    checkpoint: Path | None
    interrupted: bool


def run_steps(backend: StepBackend, source: StepSource, schedule: ScheduleConfig, first: int, end: int, *,
              checkpoint_every: int, log: MetricsLog, observer: StepLoopObserver, progress: StepProgress,
              stop_requested: Callable[[], bool], prefetch: bool = True) -> None:
    """Run steps ``first .. end - 1``; ``progress`` follows each step (it is what a fault leaves behind).

    The loop does not write the final checkpoint: the runtime does, after it (a fault ends the loop by an
    exception, and what happens then is the runtime's: a restart, or a failed run).

    ``prefetch``: prepare step k + 1's inputs in a thread while step k runs (the coordinator, whose peers
    are other processes). The local runtime passes False and computes each step's inputs when the step
    starts, as it always did: there the task's data code would otherwise run beside the peers' compute in
    one process, sharing its cores and whatever global state the two touch.
    """
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="coteach-prefetch") if prefetch else None
    future: Future[StepInputs] | None = pool.submit(source.inputs, first) if pool and first < end else None
    try:
        for step in range(first, end):
            if stop_requested():
                progress.interrupted = True
                observer.on_event(RunEvent.of(EventKind.INTERRUPTED, step=step))
                return
            plan = plan_step(schedule, step)
            inputs = future.result() if future is not None else source.inputs(step)
            backend.begin(plan, inputs)
            # prefetch only once the step is handed out: a prefetch started before a broadcast holds the
            # GIL and delays it
            future = pool.submit(source.inputs, step + 1) if pool and step + 1 < end else None
            outcomes = backend.complete(plan)
            records = [step_record(plan, rank, o.scalars, o.compute_s) for rank, o in enumerate(outcomes)]
            log.write(records)
            progress.final = records
            progress.steps_done = step + 1
            observer.on_step(plan, records)
            backend.after_step(plan, records)
            if checkpoint_every and (step + 1) % checkpoint_every == 0 and step + 1 < end:
                progress.checkpoint = backend.checkpoint(step + 1)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def newest_commit(run_dir: Path, step: int) -> tuple[bool, Path | None]:
    """Whether ``step`` is the newest committed checkpoint already, and that checkpoint's manifest (or None).

    Neither runtime rewrites a committed step (a resume of a finished run, a stop right after a restore);
    both then return the committed manifest, as they do when a peer's losses are not finite.
    """
    done = committed_step(run_dir)
    committed = None if done is None else step_dir(run_dir, done) / "manifest.json"
    return done == step, committed
