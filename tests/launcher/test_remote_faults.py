"""`coteach coordinator` + `coteach worker` when things go wrong: a lost worker readmitted after the
restart (the retryable late-HELLO path), a coordinator that dies, joins that fail, a worker that gets
too many invalid messages or checkpoint paths outside its folder. Every wait is on a log line or an
exit, with a generous ceiling; every process is killed in ``finally``. Worker exit statuses
(coteach/runtime/peer_process.py): 0 stopped, 2 rejected (or a user error such as a checkpoint path
outside its folder, one line), 3 coordinator lost, 4 protocol, 1 an error of its own."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zmq

from coteach.runtime import protocol
from tests.launcher.procs import COTEACH, ROOT, TOY, Procs, assert_none_left, trace

STEPS = 20
# timings for these tests (placement: they do not change the numbers): generous heartbeats and
# deadlines, a checkpoint every 5 steps, 0.2 s of simulated compute so that a run lasts a few seconds
RUN = ["--set", "runtime.join_timeout_s=60", "--set", "runtime.heartbeat_ivl_s=0.5",
       "--set", "runtime.step_deadline_floor_s=30", "--set", "runtime.checkpoint_every=5",
       "--set", "toy.step_sleep_s=0.2"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The toy run of STEPS steps in one process (equal bit for bit to the distributed one)."""
    run_dir = tmp_path_factory.mktemp("ref") / "run"
    done = subprocess.run([*COTEACH, "launch", "--runtime", "local", "--config", TOY, "--run-dir", str(run_dir),
                           "--steps", str(STEPS), "--no-live"], capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return trace(run_dir)


def coordinator(procs, run_dir, *extra, hb_timeout=10, steps=STEPS):
    procs.start("coordinator", [*COTEACH, "coordinator", "--config", TOY, "--peers", "2", "--bind",
                                "tcp://127.0.0.1:*", "--run-dir", str(run_dir), "--steps", str(steps), *RUN,
                                "--set", f"runtime.heartbeat_timeout_s={hb_timeout}", *extra])
    return procs.wait_for("coordinator", r"listening at (tcp://127\.0\.0\.1:\d+)", 120).group(1)


def worker(procs, name, endpoint, rank, run_dir, *extra, join_timeout=60, hb_timeout=10):
    rank_args = [] if rank is None else ["--rank", str(rank)]
    procs.start(name, [*COTEACH, "worker", "--connect", endpoint, "--task", "toy", *rank_args,
                       "--run-dir", str(run_dir), "--join-timeout", str(join_timeout), "--heartbeat-ivl", "0.5",
                       "--heartbeat-timeout", str(hb_timeout), *extra])


def wait_exit(procs, name, timeout=120):
    return procs.wait(name, timeout=timeout)


@pytest.mark.parametrize("curve", [False, True], ids=["plain", "curve"])
def test_a_lost_worker_is_readmitted_after_the_restart(tmp_path, reference, curve):
    """Worker 1's host freezes (SIGSTOP) at step 7; its supervisor (this test) starts a new worker 1 at
    once, which is told to retry (the run is in progress) until the coordinator sees the fault; then the
    restart STOPs worker 0, whose supervisor starts it again, and both are admitted to incarnation 1.
    With CURVE too (no ROUTER_HANDOVER there: readmission never relies on it, every worker process
    connects with a routing id of its own while the frozen one still holds its connection and key)."""
    from coteach.runtime.security import generate_keys

    keys = generate_keys(tmp_path / "keys", 2) if curve else None
    secure = ["--set", "runtime.curve=true", "--set", f"runtime.keys_dir={keys}"] if curve else []
    worker_keys = ["--keys", str(keys)] if curve else []
    procs = Procs(tmp_path / "logs")
    try:
        endpoint = coordinator(procs, tmp_path / "run", "--set", "runtime.max_restarts=1", *secure)
        for r in range(2):
            worker(procs, f"worker{r}", endpoint, r, tmp_path / f"host{r}", *worker_keys)
        procs.wait_for("coordinator", r"\nstep 7/", 120)
        frozen = procs.procs["worker1"]
        os.kill(frozen.pid, signal.SIGSTOP)
        worker(procs, "worker1-again", endpoint, 1, tmp_path / "host1", *worker_keys)
        procs.wait_for("worker1-again", r"not admitted yet \(the run is in progress", 120)
        procs.wait_for("coordinator", r"restart 1/1: incarnation 1, continuing at step 5", 120)
        os.killpg(frozen.pid, signal.SIGKILL)  # the frozen host's process, gone for good
        assert wait_exit(procs, "worker0") == 0  # STOPped by the restart ...
        assert "stopped by the coordinator (restart after a fault" in procs.log("worker0")
        worker(procs, "worker0-again", endpoint, 0, tmp_path / "host0", *worker_keys)  # ... and started again
        assert wait_exit(procs, "coordinator", 180) == 0, procs.log("coordinator")[-3000:]
        assert f"done after {STEPS} steps" in procs.log("coordinator")
        for name in ("worker0-again", "worker1-again"):
            assert wait_exit(procs, name) == 0, procs.log(name)[-2000:]
        assert "peers restored from step 5" in procs.log("coordinator")
        if curve:
            assert "(CURVE, 2 allow-listed keys)" in procs.log("coordinator")
        assert trace(tmp_path / "run") == reference
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


def test_workers_whose_coordinator_dies_exit_3_and_leave_nothing(tmp_path):
    procs = Procs(tmp_path / "logs")
    try:
        endpoint = coordinator(procs, tmp_path / "run", "--set", "runtime.step_deadline_floor_s=3",
                               hb_timeout=3, steps=1000)
        for r in range(2):
            worker(procs, f"worker{r}", endpoint, r, tmp_path / f"host{r}", hb_timeout=3)
        procs.wait_for("coordinator", r"\nstep 3/", 120)
        os.killpg(procs.procs["coordinator"].pid, signal.SIGKILL)
        for r in range(2):  # silent for max(heartbeat timeout, deadline floor) x 2 = 6 s, or a send that
            # cannot go out for 2 x heartbeat timeout = 6 s (killed mid-step): exit 3
            assert wait_exit(procs, f"worker{r}", 120) == 3, procs.log(f"worker{r}")[-2000:]
            assert re.search(r"(no message from|could not send to) the coordinator for 6\.0 s",
                             procs.log(f"worker{r}")), procs.log(f"worker{r}")[-2000:]
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


def test_join_timeout_fails_the_run_and_stops_the_worker_that_joined(tmp_path):
    procs = Procs(tmp_path / "logs")
    try:
        endpoint = coordinator(procs, tmp_path / "run", "--set", "runtime.join_timeout_s=8")
        worker(procs, "worker0", endpoint, 0, tmp_path / "host0")
        worker(procs, "wrong-task", endpoint, 1, tmp_path / "host1", "--task", "flow")
        assert wait_exit(procs, "wrong-task") == 2  # not retryable: exit at once
        assert "rejected by the coordinator" in procs.log("wrong-task") and "task" in procs.log("wrong-task")
        assert wait_exit(procs, "coordinator") == 1
        assert "only 1 of 2 peers joined within 8 s" in procs.log("coordinator")
        assert "Traceback" not in procs.log("coordinator")
        assert wait_exit(procs, "worker0", 60) == 0  # STOPped, not left waiting
        assert "stopped by the coordinator (the run failed to start)" in procs.log("worker0")
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


def test_a_surplus_worker_is_refused_and_the_run_is_unharmed(tmp_path, reference):
    procs = Procs(tmp_path / "logs")
    try:
        endpoint = coordinator(procs, tmp_path / "run", "--set", "toy.step_sleep_s=0.8")
        for r in range(2):
            worker(procs, f"worker{r}", endpoint, r, tmp_path / f"host{r}")
        procs.wait_for("coordinator", r"\nstep 2/", 120)
        worker(procs, "surplus", endpoint, None, tmp_path / "host2", join_timeout=3)
        assert wait_exit(procs, "surplus") == 2, procs.log("surplus")
        assert "rejected by the coordinator: the run is in progress" in procs.log("surplus")
        assert wait_exit(procs, "coordinator", 180) == 0, procs.log("coordinator")[-3000:]
        assert "late_hello" in procs.log("coordinator")  # counted among the rejected messages
        for r in range(2):
            assert wait_exit(procs, f"worker{r}") == 0
        assert trace(tmp_path / "run") == reference
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


def test_ctrl_c_while_joining(tmp_path):
    """`coteach coordinator` waiting for workers, and `coteach launch` while its peers start: one line,
    status 1, nothing left behind."""
    procs = Procs(tmp_path / "logs")
    try:
        coordinator(procs, tmp_path / "run")
        procs.wait_for("coordinator", r"training steps 0\.\.", 60)  # its Ctrl-C handler is in place
        procs.procs["coordinator"].send_signal(signal.SIGINT)
        assert wait_exit(procs, "coordinator") == 1
        log = procs.log("coordinator")
        assert "run failed: interrupted while waiting for peers to join" in log and "Traceback" not in log
        procs.start("launch", [*COTEACH, "launch", "--config", TOY, "--run-dir", str(tmp_path / "launch"),
                               "--no-live"])
        procs.wait_for("launch", r"training steps 0\.\.", 120)  # the peers are still starting
        procs.procs["launch"].send_signal(signal.SIGINT)
        assert wait_exit(procs, "launch") == 1
        assert "interrupted while waiting for peers to join" in procs.log("launch")
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


def test_a_worker_with_no_coordinator_exits_3_in_its_join_timeout(tmp_path):
    procs = Procs(tmp_path / "logs")
    try:
        worker(procs, "alone", f"ipc://{tmp_path}/nobody", 0, tmp_path / "host", join_timeout=2)
        assert wait_exit(procs, "alone", 60) == 3
        lines = [ln for ln in procs.log("alone").splitlines() if ln.strip()]
        assert lines == [f"coteach peer: could not connect to the coordinator at ipc://{tmp_path}/nobody within "
                         "2.0 s (not running or unreachable; with CURVE: this worker's key is not allow-listed or "
                         "coordinator.key is not the coordinator's)"], lines
    finally:
        procs.kill_all()


# -- a real worker against a scripted coordinator ----------------------------------------------------

class FakeCoordinator:
    """A ROUTER in this test that admits one real `coteach worker` and then sends what the test says."""

    def __init__(self, tmp_path: Path, **runtime):
        from tests.runtime.test_distributed import toy_config

        self.cfg = toy_config(pin_cores=False, **runtime)
        self.ctx = zmq.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        self.endpoint = f"ipc://{tmp_path}/coord"
        self.router.bind(self.endpoint)
        self.stop_pings = threading.Event()
        self.rid: bytes | None = None

    def admit(self) -> None:
        rid, hello = self.recv(protocol.HELLO)
        self.rid = rid
        self.router.send_multipart([rid, *protocol.welcome(0, "r1", 0, self.cfg.yaml_text())])

    def recv(self, kind: str, timeout: float = 60.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.router.poll(200):
                rid, *frames = self.router.recv_multipart()
                if rid.endswith(b"/hb"):
                    continue
                msg = protocol.decode(frames)
                if msg.kind == kind:
                    return rid, msg
        raise AssertionError(f"no {kind} from the worker within {timeout} s")

    def send(self, frames) -> None:
        self.router.send_multipart([self.rid, *frames])

    def close(self) -> None:
        self.router.close(0)
        self.ctx.term()


def test_a_worker_escalates_after_max_bad_messages_with_status_4(tmp_path):
    """The run's runtime.max_bad_messages (3) holds for the worker too: it reports, then exits 4."""
    fake = FakeCoordinator(tmp_path, max_bad_messages=3)
    procs = Procs(tmp_path / "logs")
    try:
        worker(procs, "worker", fake.endpoint, 0, tmp_path / "host")
        fake.admit()
        for parts in ([b"\xc1"], [bytes(5000)], [b"\x81\xa4type\xa4WHAT"]):
            fake.send(parts)
        _, error = fake.recv(protocol.ERROR)
        assert "too many invalid messages" in error.fields["message"]
        assert wait_exit(procs, "worker", 60) == 4
        log = procs.log("worker")
        assert log.count("dropped a bad message") == 3 and "gave up after 3 invalid messages" in log
        assert "Traceback" not in log
    finally:
        procs.kill_all()
        fake.close()


@pytest.mark.parametrize("kind, path", [
    ("CKPT", "../outside.pt"), ("CKPT", "checkpoints/../../outside.pt"), ("RESTORE", "/etc/passwd"),
    ("CKPT", "link/peer0.pt"),
])
def test_a_worker_refuses_checkpoint_paths_outside_its_run_folder(tmp_path, kind, path):
    host = tmp_path / "host"
    host.mkdir()
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", host / "link")  # inside by name, outside once resolved
    fake = FakeCoordinator(tmp_path)
    procs = Procs(tmp_path / "logs")
    try:
        worker(procs, "worker", fake.endpoint, 0, host)
        fake.admit()
        sha = "0" * 64
        fake.send(protocol.ckpt(0, 3, path) if kind == "CKPT" else protocol.restore(0, 3, path, sha))
        _, error = fake.recv(protocol.ERROR)
        assert "lies outside the run folder" in error.fields["message"], error.fields
        assert wait_exit(procs, "worker", 60) == 2  # a CheckpointError: one line, as every user error
        log = procs.log("worker")
        assert "coteach: error:" in log and "lies outside the run folder" in log and "Traceback" not in log
        assert not (tmp_path / "outside.pt").exists() and not list((tmp_path / "elsewhere").iterdir())
    finally:
        procs.kill_all()
        fake.close()
