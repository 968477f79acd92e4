"""SIGTERM is Ctrl-C: a graceful stop on either signal, 128 + the signal as the exit status."""
from __future__ import annotations

import os
import signal

import pytest
import torch

from coteach.runtime.local import LocalRuntime, RunObserver
from coteach.runtime.stop_signals import GracefulStop, Terminated, exit_status, raise_on_sigterm, signal_name
from tests.runtime.toy_helpers import toy_run, toy_task


def test_either_signal_calls_the_stop_and_the_first_one_is_kept():
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    seen = []
    with GracefulStop(seen.append) as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
    assert seen == [signal.SIGTERM, signal.SIGINT] and stop.signum == signal.SIGTERM
    assert {sig: signal.getsignal(sig) for sig in before} == before  # handlers given back


def test_exit_statuses_and_names():
    assert exit_status(signal.SIGTERM) == 143 and exit_status(signal.SIGINT) == 130
    assert exit_status(None) == 130  # a stop requested by code, as Ctrl-C
    assert signal_name(signal.SIGTERM) == "SIGTERM" and signal_name(None) == "SIGINT"


def test_sigterm_outside_a_run_unwinds_like_ctrl_c():
    previous = signal.getsignal(signal.SIGTERM)
    try:
        raise_on_sigterm()
        with pytest.raises(KeyboardInterrupt) as info:
            os.kill(os.getpid(), signal.SIGTERM)
            signal.sigtimedwait([], 0)  # let the handler run
        assert isinstance(info.value, Terminated) and info.value.signum == signal.SIGTERM
    finally:
        signal.signal(signal.SIGTERM, previous)


class _SigtermAt(RunObserver):
    def __init__(self, step: int):
        self.step = step

    def on_step(self, plan, records) -> None:
        if plan.step == self.step:
            os.kill(os.getpid(), signal.SIGTERM)


def test_sigterm_finishes_the_step_checkpoints_and_resume_equals_the_straight_run(tmp_path):
    run = toy_run(peers=2)
    straight = LocalRuntime(toy_task(run), run, tmp_path / "straight", run_id="r", config_hash="h")
    straight.train()
    stopped = LocalRuntime(toy_task(run), run, tmp_path / "stopped", run_id="r", config_hash="h",
                           observer=_SigtermAt(6))
    result = stopped.train()
    assert result.interrupted and result.stop_signal == signal.SIGTERM and result.steps_done == 7
    assert result.checkpoint is not None and "step_00000007" in str(result.checkpoint)
    resumed = LocalRuntime(toy_task(run), run, tmp_path / "stopped", run_id="r", config_hash="h")
    assert resumed.train(resume=True).steps_done == run.schedule.total_steps
    for a, b in zip(straight.peers, resumed.peers):
        assert torch.equal(a.weight, b.weight)
