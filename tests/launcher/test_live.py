"""`coteach launch` under a pseudo-terminal: the live view, a clean end, Ctrl-C; and `coteach monitor`
following a distributed run over its telemetry."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coteach.runtime.checkpoint import read_latest
from coteach.runtime.sockets import free_tcp_port
from tests.launcher.procs import FAST, assert_none_left
from tests.launcher.ptys import run_in_pty

ROOT = Path(__file__).resolve().parents[2]
COTEACH = [sys.executable, "-m", "launcher.cli"]
SMALL = ["--set", "model.channels=[8,16,24]", "--set", "model.decoder_channels=[16,16,16,8,8]",
         "--set", "data.synthetic.height=32", "--set", "data.synthetic.width=48", "--set", "batch_size=2"]
SHOW_CURSOR = "\x1b[?25h"  # what rich.live writes when it stops
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def plain(text: str) -> str:
    return ANSI.sub("", text).replace("\r", "")


def test_launch_shows_the_live_view_and_ends_cleanly(tmp_path):
    run = tmp_path / "run"
    rc, out = run_in_pty([*COTEACH, "launch", "--runtime", "local", "--config", "configs/demo.yaml", "--steps", "3",
                          "--run-dir", str(run), *SMALL], timeout=120, cwd=ROOT)
    text = plain(out)
    assert rc == 0, text[-3000:]
    assert text.index(f"run folder {run}") < text.index("coteach · run")  # said before the live view
    for part in ("progress", "schedule R 1.000", "lambda2 0.000", "occluded", "filtered", "disagree",
                 "checkpoint at step 3", "3/3"):
        assert part in text, part
    assert re.search(r"^\s*0\s+done\s+\d+\s+\S+\s+cpu\s+\d+\.\d{4}", text, re.M), text[-3000:]
    assert SHOW_CURSOR in out  # the live view was stopped
    tail = text[text.rindex("coteach: done"):]
    assert "coteach: done after 3 steps" in tail and "steps/s" in tail
    assert f"checkpoint: {run}/checkpoints/step_00000003/manifest.json" in tail
    assert f"coteach infer --checkpoint {run}/checkpoints/step_00000003/manifest.json" in tail
    assert "step 1/3" not in text  # no plain lines on a terminal


@pytest.mark.slow
def test_ctrl_c_under_the_live_view_and_a_monitor_over_telemetry(tmp_path):
    run = tmp_path / "run"
    port = free_tcp_port()
    mon_log = tmp_path / "monitor.log"
    with open(mon_log, "wb") as fh:
        monitor = subprocess.Popen([*COTEACH, "monitor", "--connect", f"tcp://127.0.0.1:{port}", "--timeout", "60"],
                                   stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
    sent: list[float] = []

    def ctrl_c_after_step_4(master: int, out: bytes) -> bool:
        if re.search(rb"\b[4-9]/100\b", out):
            os.write(master, b"\x03")  # the terminal sends SIGINT to the whole foreground group
            sent.append(time.monotonic())
            return True
        return False

    try:
        rc, out = run_in_pty([*COTEACH, "launch", "--config", "configs/toy.yaml", "--run-dir", str(run),
                              "--set", "toy.step_sleep_s=0.1", *FAST,
                              "--set", f"runtime.telemetry_bind=tcp://127.0.0.1:{port}"],
                             timeout=120, cwd=ROOT, on_output=ctrl_c_after_step_4)
        monitor.wait(timeout=60)
    finally:
        if monitor.poll() is None:
            monitor.kill()
            monitor.wait(timeout=10)
    text = plain(out)
    assert sent and rc == 130, text[-3000:]
    assert f"coteach monitor --connect tcp://127.0.0.1:{port}" in text
    assert SHOW_CURSOR in out and "interrupted: checkpointing step" in text
    assert f"resume with: coteach launch --resume {run}" in text
    step = read_latest(run).step
    assert 4 <= step < 100
    assert_none_left(f"--run-dir {run}")  # no peer left behind
    log = mon_log.read_text()
    assert monitor.returncode == 0, log
    assert "peer 0 joined" in log and "peer 1 joined" in log
    assert re.search(r"^step \d+/100 epoch", log, re.M), log
    assert f"coteach: interrupted after {step} steps" in log and f"resume with: coteach launch --resume {run}" in log
