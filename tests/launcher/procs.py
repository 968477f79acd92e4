"""Bounded subprocesses for the multi-host tests: every process logs to a file, every wait has a
timeout, and :meth:`Procs.kill_all` (call it in ``finally``) leaves nothing behind."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Mapping, Sequence

ROOT = Path(__file__).resolve().parents[2]
COTEACH = [sys.executable, "-m", "launcher.cli"]
TOY = str(ROOT / "configs" / "toy.yaml")

#: Runtime timings for tests (placement only: they do not change the numbers or the config hash).
FAST = ["--set", "runtime.join_timeout_s=60", "--set", "runtime.heartbeat_ivl_s=0.5",
        "--set", "runtime.heartbeat_timeout_s=10", "--set", "runtime.step_deadline_floor_s=30"]


class Procs:
    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self._files: list = []

    def start(self, name: str, args: Sequence[str], prefix: Sequence[str] = (),
              env: Mapping[str, str] | None = None) -> subprocess.Popen:
        out = open(self.log_dir / f"{name}.log", "wb")
        self._files.append(out)
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONFAULTHANDLER="1", **(env or {}))
        proc = subprocess.Popen([*prefix, *args], stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, cwd=ROOT, env=env, start_new_session=True)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def wait(self, name: str, timeout: float) -> int:
        proc = self.procs[name]
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            try:  # PYTHONFAULTHANDLER: SIGABRT writes every thread's stack into its log
                os.kill(proc.pid, signal.SIGABRT)
                proc.wait(timeout=5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
            raise AssertionError(f"{name} still running after {timeout} s; its log:\n{self.log(name)[-6000:]}") from None

    def wait_for(self, name: str, pattern: str, timeout: float) -> re.Match:
        """The first match of ``pattern`` in ``name``'s log, waiting at most ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            match = re.search(pattern, self.log(name))
            if match:
                return match
            if self.procs[name].poll() is not None:
                raise AssertionError(f"{name} exited ({self.procs[name].returncode}) before printing "
                                     f"{pattern!r}; its log:\n{self.log(name)[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{name} did not print {pattern!r} within {timeout} s; its log:\n"
                                     f"{self.log(name)[-3000:]}")
            time.sleep(0.1)

    def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)  # its own session: the whole group
                except ProcessLookupError:
                    pass
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        for fh in self._files:
            fh.close()
        self._files.clear()


def processes_mentioning(marker: str) -> list[tuple[int, str]]:
    """(pid, command line) of every live process whose command line contains ``marker``."""
    found = []
    me = os.getpid()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        try:
            raw = (entry / "cmdline").read_bytes()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state == "Z":
            continue
        cmd = raw.replace(b"\0", b" ").decode(errors="replace")
        if marker in cmd:
            found.append((int(entry.name), cmd))
    return found


def assert_none_left(marker: str, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while (left := processes_mentioning(marker)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert left == [], f"processes left behind: {left}"


def trace(run_dir: Path) -> list[dict]:
    """metrics.jsonl without the timings: what must be identical between two runs."""
    from coteach.runtime.metrics import read_metrics

    return [{k: v for k, v in r.items() if not k.endswith("_s")} for r in read_metrics(Path(run_dir) / "metrics.jsonl")]
