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
from tests.launcher.procs import COTEACH, ROOT, TOY, Procs, assert_none_left, processes_mentioning, trace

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


@pytest.mark.slow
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
        # a heartbeat timeout of 30 s: the new worker 1 (a fresh interpreter importing torch) must ask
        # to join before the coordinator faults the frozen one
        endpoint = coordinator(procs, tmp_path / "run", "--set", "runtime.max_restarts=1", *secure, hb_timeout=30)
        for r in range(2):
            worker(procs, f"worker{r}", endpoint, r, tmp_path / f"host{r}", *worker_keys, hb_timeout=30)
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_join_timeout_fails_the_run_and_stops_the_worker_that_joined(tmp_path):
    procs = Procs(tmp_path / "logs")
    try:
        endpoint = coordinator(procs, tmp_path / "run", "--set", "runtime.join_timeout_s=30")
        worker(procs, "worker0", endpoint, 0, tmp_path / "host0")
        procs.wait_for("coordinator", r"peer 0 joined", 30)  # the one that joins, before the one that cannot
        worker(procs, "wrong-task", endpoint, 1, tmp_path / "host1", "--task", "flow")
        assert wait_exit(procs, "wrong-task") == 2  # not retryable: exit at once
        assert "rejected by the coordinator" in procs.log("wrong-task") and "task" in procs.log("wrong-task")
        assert wait_exit(procs, "coordinator") == 1
        assert "only 1 of 2 peers joined within 30 s" in procs.log("coordinator")
        assert "Traceback" not in procs.log("coordinator")
        assert wait_exit(procs, "worker0", 60) == 0  # STOPped, not left waiting
        assert "stopped by the coordinator (the run failed to start)" in procs.log("worker0")
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


@pytest.mark.slow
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


def test_ctrl_c_while_joining_coteach_coordinator_exits_130(tmp_path):
    """`coteach coordinator` waiting for its second worker: Ctrl-C is an interruption like one during the
    steps (status 130, the resume command), the worker that joined is STOPped, nothing is left behind."""
    procs = Procs(tmp_path / "logs")
    try:
        endpoint = coordinator(procs, tmp_path / "run")
        worker(procs, "worker0", endpoint, 0, tmp_path / "host0")
        procs.wait_for("coordinator", r"peer 0 joined", 120)  # one of two: still joining
        os.killpg(procs.procs["coordinator"].pid, signal.SIGINT)  # as a terminal's Ctrl-C: its process group
        assert wait_exit(procs, "coordinator") == 130, procs.log("coordinator")[-3000:]
        log = procs.log("coordinator")
        assert "interrupted while waiting for peers to join (1 of 2 had joined)" in log, log[-3000:]
        assert "coteach: interrupted after 0 steps" in log
        assert f"resume with: coteach coordinator --resume {tmp_path / 'run'} --bind tcp://127.0.0.1:*" in log
        assert "run failed" not in log and "Traceback" not in log
        assert wait_exit(procs, "worker0", 60) == 0  # STOPped, not left waiting
        assert "stopped by the coordinator (interrupted while peers were joining)" in procs.log("worker0")
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


@pytest.mark.slow
@pytest.mark.parametrize("target", ["coordinator", "worker1"])
def test_sigterm_mid_run_checkpoints_and_resume_gives_the_clean_trace(tmp_path, reference, target):
    """SIGTERM (a Kubernetes eviction, Slurm) to `coteach coordinator`, or to one of its workers (which
    sends LEAVE): the step finishes, is checkpointed, every worker is STOPped, the coordinator exits 143
    with the resume command; resumed with fresh workers, the run equals the one nobody stopped."""
    from coteach.runtime.checkpoint import read_latest

    procs = Procs(tmp_path / "logs")
    try:
        endpoint = coordinator(procs, tmp_path / "run")
        for r in range(2):
            worker(procs, f"worker{r}", endpoint, r, tmp_path / f"host{r}")
        procs.wait_for("coordinator", r"\nstep 4/", 120)
        procs.procs[target].send_signal(signal.SIGTERM)
        assert wait_exit(procs, "coordinator") == 143, procs.log("coordinator")[-3000:]
        log = procs.log("coordinator")
        step = read_latest(tmp_path / "run").step
        assert 4 <= step < STEPS and f"checkpoint at step {step}" in log, log[-3000:]
        assert f"resume with: coteach coordinator --resume {tmp_path / 'run'}" in log and "Traceback" not in log
        for r in range(2):
            assert wait_exit(procs, f"worker{r}", 60) == (143 if f"worker{r}" == target else 0)
        procs.start("resumed", [*COTEACH, "coordinator", "--resume", str(tmp_path / "run"), "--bind",
                                "tcp://127.0.0.1:*", "--steps", str(STEPS - step)])
        endpoint = procs.wait_for("resumed", r"listening at (tcp://127\.0\.0\.1:\d+)", 120).group(1)
        for r in range(2):
            worker(procs, f"again{r}", endpoint, r, tmp_path / f"host{r}")
        assert wait_exit(procs, "resumed", 180) == 0, procs.log("resumed")[-3000:]
        assert trace(tmp_path / "run") == reference
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


def _peer_processes(run_dir: Path) -> list[int]:
    return [pid for pid, cmd in processes_mentioning(str(run_dir)) if "launcher.worker" in cmd]


def test_ctrl_c_while_joining_coteach_launch_exits_130(tmp_path):
    """`coteach launch` while its peers are still starting (held stopped from the moment they exist, so
    that they cannot join first): a Ctrl-C on the terminal (SIGINT to the launcher's process group) exits
    130 with the resume command, and ends the peers, which are in process groups of their own (the
    signal never reached them: they do not die of it while they import their task)."""
    run_dir = tmp_path / "launch"
    procs = Procs(tmp_path / "logs")
    held: list[int] = []
    try:
        procs.start("launch", [*COTEACH, "launch", "--config", TOY, "--run-dir", str(run_dir), "--no-live",
                               "--set", "runtime.join_timeout_s=120"])
        deadline = time.monotonic() + 120
        while len(held) < 2:  # SIGSTOP each peer as soon as it is exec'd (its HELLO is seconds away)
            for pid in _peer_processes(run_dir):
                if pid not in held:
                    os.kill(pid, signal.SIGSTOP)
                    held.append(pid)
            assert time.monotonic() < deadline and procs.procs["launch"].poll() is None, procs.log("launch")
            time.sleep(0.005)
        procs.wait_for("launch", r"training steps 0\.\.", 120)  # its Ctrl-C handler is in place
        assert "joined" not in procs.log("launch"), procs.log("launch")
        for pid in held:
            assert os.getpgid(pid) == pid != os.getpgid(procs.procs["launch"].pid)
        os.killpg(procs.procs["launch"].pid, signal.SIGINT)
        assert wait_exit(procs, "launch") == 130, procs.log("launch")[-3000:]
        log = procs.log("launch")
        assert "interrupted while waiting for peers to join (0 of 2 had joined)" in log, log[-3000:]
        assert f"resume with: coteach launch --resume {run_dir}" in log
        assert "run failed" not in log and "Traceback" not in log
        for rank in range(2):  # ended by the launcher (SIGTERM), not by the Ctrl-C
            assert "KeyboardInterrupt" not in (run_dir / "logs" / f"peer{rank}.log").read_text()
    finally:
        for pid in held:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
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


def test_a_worker_that_fails_on_its_own_reports_it_and_exits_1(tmp_path):
    """An error of the worker's own (the raise drill, on the CKPT of step 3): ERROR to the coordinator
    with the exception, then status 1."""
    fake = FakeCoordinator(tmp_path, faults=["raise:0:3@ckpt"])
    procs = Procs(tmp_path / "logs")
    try:
        worker(procs, "worker", fake.endpoint, 0, tmp_path / "host")
        fake.admit()
        fake.send(protocol.ckpt(0, 3, "checkpoints/step_00000003/peer0.pt"))
        _, error = fake.recv(protocol.ERROR)
        assert error.fields["message"] == "RuntimeError: injected fault", error.fields
        assert wait_exit(procs, "worker", 60) == 1, procs.log("worker")
        assert "RuntimeError: injected fault" in procs.log("worker")
        assert not (tmp_path / "host" / "checkpoints").exists()  # the drill acts before writing
    finally:
        procs.kill_all()
        fake.close()
    assert_none_left(str(tmp_path))


@pytest.mark.parametrize("kind, path", [
    ("CKPT", "../outside.pt"), ("CKPT", "checkpoints/../../outside.pt"), ("RESTORE", "/etc/passwd"),
    ("CKPT", "link/peer0.pt"),
])
@pytest.mark.slow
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


@pytest.mark.parametrize("when,sig", [("joining", signal.SIGINT), ("joining", signal.SIGTERM),
                                      ("member-stop", signal.SIGTERM), ("member-twice", signal.SIGINT)])
def test_a_stop_signal_ends_a_worker_with_status_128_plus_the_signal(tmp_path, when, sig):
    """`coteach worker` started by hand; SIGTERM is Ctrl-C (SIGINT). Signalled while it waits for its WELCOME
    (the coordinator has its HELLO and has not answered): it leaves at once. Once a member, it tells the
    coordinator (LEAVE: the run then stops after the step, with a checkpoint) and keeps serving until the
    STOP; a second signal makes it leave at once, telling the coordinator first (which faults it then
    instead of after its heartbeats). One line each, status 130 or 143, nothing left behind."""
    name = signal.Signals(sig).name
    fake = FakeCoordinator(tmp_path)
    procs = Procs(tmp_path / "logs")
    try:
        worker(procs, "worker", fake.endpoint, 0, tmp_path / "host")
        pid = procs.procs["worker"].pid
        if when == "joining":
            fake.recv(protocol.HELLO)
            os.kill(pid, sig)
        else:
            fake.admit()
            procs.wait_for("worker", r"coteach peer 0: pid \d+", 60)  # joined and built its task
            os.kill(pid, sig)
            _, leave = fake.recv(protocol.LEAVE)
            assert leave.fields["signal"] == sig, leave.fields
            procs.wait_for("worker", rf"coteach peer 0: {name}: the run stops after this step, with a checkpoint "
                                     rf"\({name} again to leave now\)", 60)
            assert procs.procs["worker"].poll() is None  # still a member
            if when == "member-stop":
                fake.send(protocol.stop("run finished"))
            else:
                os.kill(pid, sig)
                _, error = fake.recv(protocol.ERROR)
                assert error.fields["message"] == f"interrupted ({name})", error.fields
        assert wait_exit(procs, "worker", 60) == 128 + sig, procs.log("worker")
        log = procs.log("worker")
        last = "stopped by the coordinator (run finished)" if when == "member-stop" else \
            f"coteach peer: interrupted ({name})"
        assert log.rstrip().splitlines()[-1].endswith(last) and "Traceback" not in log, log
    finally:
        procs.kill_all()
        fake.close()
    assert_none_left(str(tmp_path))
