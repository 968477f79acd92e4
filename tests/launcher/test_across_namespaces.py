"""Across hosts, simulated by network namespaces joined by veth links (tests/launcher/netns.py), with CURVE:
a torchrun gang over two "nodes" trains exactly like ``coteach launch``; a link taken down mid-run is
detected within the heartbeat bound and handled as ``runtime.max_restarts`` says. Every process is
bounded and killed in ``finally``; no namespace or process is left."""
from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coteach.runtime.security import generate_keys
from tests.launcher.netns import Hosts
from tests.launcher.procs import COTEACH, FAST, ROOT, TOY, Procs, assert_none_left, trace

STEPS = 20
TORCHRUN = [str(Path(sys.executable).with_name("torchrun"))]
HEARTBEAT_S = 5.0  # runtime.heartbeat_timeout_s of the link test: the detection bound


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("ref") / "run"
    done = subprocess.run([*COTEACH, "launch", "--config", TOY, "--run-dir", str(run_dir), "--steps", str(STEPS),
                           "--no-live", *FAST], capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return trace(run_dir)


@pytest.mark.slow
@pytest.mark.parametrize("drill", [None, "nan:1:12"])
@pytest.mark.timeout(900)
def test_torchrun_gang_over_two_namespaces_with_curve_equals_coteach_launch(tmp_path, reference, drill):
    """With a drill the coordinator (node 0) faults peer 1 (node 1) and exits 1, the peers it stops exit
    5, and both nodes' torchrun restart the gang, which resumes at step 10: the same trace."""
    net = Hosts(["node1"])  # the hub is node 0
    procs = Procs(tmp_path / "logs")
    try:
        keys = generate_keys(tmp_path / "keys", 2)
        link = net.links["node1"]
        gang = ["--nnodes", "2", "--rdzv-backend", "c10d", "--rdzv-endpoint", f"{link.hub_ip}:29411",
                "--rdzv-id", f"netns-{net.tag}", "--max-restarts", "1" if drill else "0", "--monitor-interval", "0.1"]
        run = ["-m", "coteach", "elastic", "--config", TOY, "--peers", "2", "--run-dir", str(tmp_path / "run"),
               "--steps", str(STEPS), "--no-live", *FAST, "--set", "runtime.curve=true",
               "--set", f"runtime.keys_dir={keys}"]
        if drill:
            run += ["--set", "runtime.checkpoint_every=5", "--set", f"runtime.faults=[{drill}]"]
        # one process on node 0, two on node 1; the rendezvous sorts nodes by address, so node 0 (the
        # lower one) is group rank 0 and runs RANK 0, the coordinator
        procs.start("node0", [*TORCHRUN, *gang, "--nproc-per-node", "1", "--local-addr", link.hub_ip,
                              "--rdzv-conf", "is_host=1", *run], prefix=net.prefix("hub"))
        procs.start("node1", [*TORCHRUN, *gang, "--nproc-per-node", "2", "--local-addr", link.host_ip,
                              "--rdzv-conf", "is_host=0", *run], prefix=net.prefix("node1"))
        assert procs.wait("node0", timeout=200) == 0, procs.log("node0")[-4000:] + procs.log("node1")[-3000:]
        assert procs.wait("node1", timeout=60) == 0, procs.log("node1")[-4000:]
        head, far = procs.log("node0"), procs.log("node1")
        assert "coordinator listening at tcp://0.0.0.0:" in head and "CURVE, 2 allow-listed keys" in head
        assert f"done after {STEPS} steps" in head
        assert "coteach peer 0:" in far and "coteach peer 1:" in far  # both peers ran on node 1
        if drill:
            assert "peer 1 failed at step 12: sent teaching map" in head and "stopped by the coordinator (giving up" in far
            assert "torchrun gang 1 of 3 processes: coordinator + 2 peers, continuing" in head
            assert "peers restored from step 10" in head
        assert trace(tmp_path / "run") == reference
        assert net.pids() == []
    finally:
        procs.kill_all()
        net.close()
    assert_none_left(str(tmp_path))


def _worker(procs: Procs, net: Hosts, name: str, rank: int, keys: Path, tmp_path: Path) -> None:
    link = net.links[f"host{rank}"]
    procs.start(name, [*COTEACH, "worker", "--connect", f"tcp://{link.hub_ip}:5555", "--task", "toy",
                       "--keys", str(keys), "--rank", str(rank), "--run-dir", str(tmp_path / f"host{rank}"),
                       "--join-timeout", "60", "--heartbeat-ivl", "0.5", "--heartbeat-timeout", str(HEARTBEAT_S)],
                prefix=net.prefix(f"host{rank}"))


# restarts=1 once aborted the coordinator in libzmq when the cut peer came back (the ZMTP PINGs queued
# behind its heartbeats; coteach/runtime/sockets.py, tests/runtime/test_zmtp_abort.py): fixed, no xfail
@pytest.mark.slow
@pytest.mark.parametrize("restarts", [0, 1])
@pytest.mark.timeout(900)
def test_a_link_taken_down_mid_run_is_detected_within_the_heartbeat_bound(tmp_path, reference, restarts):
    net = Hosts(["host0", "host1"])
    procs = Procs(tmp_path / "logs")
    try:
        keys = generate_keys(tmp_path / "keys", 2)
        # slow steps (toy.step_sleep_s changes no number) so that the link goes down mid-run; the step
        # deadline's floor (10 s) is above the heartbeat bound, so the heartbeats must be what detects it
        procs.start("coordinator", [
            *COTEACH, "coordinator", "--config", TOY, "--peers", "2", "--bind", "tcp://0.0.0.0:5555",
            "--run-dir", str(tmp_path / "run"), "--steps", str(STEPS), "--no-live",
            "--set", "runtime.curve=true", "--set", f"runtime.keys_dir={keys}",
            "--set", "runtime.join_timeout_s=60", "--set", "runtime.heartbeat_ivl_s=0.5",
            "--set", f"runtime.heartbeat_timeout_s={HEARTBEAT_S}", "--set", "runtime.step_deadline_floor_s=10",
            "--set", "runtime.checkpoint_every=5", "--set", f"runtime.max_restarts={restarts}",
            "--set", "toy.step_sleep_s=0.3"], prefix=net.prefix("hub"))
        procs.wait_for("coordinator", r"listening at tcp://0\.0\.0\.0:5555 \(CURVE", 90)
        for rank in range(2):
            _worker(procs, net, f"worker{rank}", rank, keys, tmp_path)
        procs.wait_for("coordinator", rf"step 8/{STEPS} ", 120)
        net.set_link("host1", up=False)
        down = time.monotonic()
        fault = procs.wait_for("coordinator", r"fault: peer 1 at step (\d+): no heartbeat for ([\d.]+) s",
                               HEARTBEAT_S + 30)
        detected = time.monotonic() - down
        print(f"link down -> fault after {detected:.2f} s (silence {fault.group(2)} s, bound {HEARTBEAT_S} s)")
        # the bound: heartbeat_timeout_s after the last heartbeat (one interval, 0.5 s, before the cut at
        # most), plus this test's 0.1 s log polling and a loaded 2-core machine's slack (a starved
        # coordinator checks its peers' heartbeats late); measured on an idle one: 4.94-5.06 s
        assert detected <= HEARTBEAT_S + 5.0, f"detected after {detected:.2f} s"
        assert HEARTBEAT_S <= float(fault.group(2)) <= HEARTBEAT_S + 4.0
        assert int(fault.group(1)) >= 8
        if restarts == 0:
            assert procs.wait("coordinator", timeout=60) == 1
            assert re.search(r"run failed: peer 1 failed at step \d+: no heartbeat .*max_restarts=0\)",
                             procs.log("coordinator"))
            assert procs.wait("worker0", timeout=60) == 0  # STOPped: the run is over
            net.set_link("host1", up=True)
            assert procs.wait("worker1", timeout=60) in (0, 3)  # the STOP, once through, or silence
        else:
            assert procs.wait_for("coordinator", r"restart 1/1: incarnation 1, continuing at step (5|10)", 30)
            assert procs.wait("worker0", timeout=60) == 0  # STOPped for the restart
            net.set_link("host1", up=True)
            # the cut-off peer ends by itself: the delayed STOP, or its coordinator silent too long
            assert procs.wait("worker1", timeout=60) in (0, 3)
            for rank in range(2):  # what their supervisor does: start them again; the coordinator readmits
                _worker(procs, net, f"worker{rank}b", rank, keys, tmp_path)
            assert procs.wait("coordinator", timeout=150) == 0, procs.log("coordinator")[-4000:]
            assert f"done after {STEPS} steps" in procs.log("coordinator")
            assert trace(tmp_path / "run") == reference
            for rank in range(2):
                assert procs.wait(f"worker{rank}b", timeout=30) == 0
        assert net.pids() == []
    finally:
        procs.kill_all()
        net.close()
    assert_none_left(str(tmp_path))
