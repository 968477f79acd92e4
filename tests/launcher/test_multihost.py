"""`coteach coordinator` + `coteach worker --connect` (as on separate hosts) train exactly like
`coteach launch`: over tcp loopback, then across two network namespaces joined by a veth pair (with
CURVE, as across real hosts). Every process is bounded and killed in ``finally``."""
from __future__ import annotations

import os
import shutil
import subprocess
import uuid

import pytest

from coteach.runtime.security import generate_keys
from tests.launcher.procs import COTEACH, FAST, ROOT, TOY, Procs, assert_none_left, processes_mentioning, trace

STEPS = 20


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The ipc `coteach launch` run of the toy config."""
    run_dir = tmp_path_factory.mktemp("ref") / "run"
    done = subprocess.run([*COTEACH, "launch", "--config", TOY, "--run-dir", str(run_dir),
                           "--steps", str(STEPS), "--no-live", *FAST],
                          capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    recs = trace(run_dir)
    assert len(recs) == 2 * STEPS
    return recs


def _coordinator_args(run_dir, bind, *extra):
    return [*COTEACH, "coordinator", "--config", TOY, "--peers", "2", "--bind", bind,
            "--run-dir", str(run_dir), "--steps", str(STEPS), *FAST, *extra]


def _worker_args(connect, rank, run_dir, *extra):
    rank_args = [] if rank is None else ["--rank", str(rank)]
    return [*COTEACH, "worker", "--connect", connect, "--task", "toy", *rank_args,
            "--run-dir", str(run_dir), "--join-timeout", "60", "--heartbeat-ivl", "0.5",
            "--heartbeat-timeout", "10", *extra]


def _finish(procs: Procs, names: list[str]) -> None:
    rc = procs.wait("coordinator", timeout=150)
    assert rc == 0, procs.log("coordinator")[-3000:]
    assert f"done after {STEPS} steps" in procs.log("coordinator")
    for name in names:
        assert procs.wait(name, timeout=30) == 0, procs.log(name)[-3000:]


@pytest.mark.slow
def test_coordinator_and_workers_over_tcp_equal_the_ipc_launch(tmp_path, reference):
    procs = Procs(tmp_path / "logs")
    try:
        procs.start("coordinator", _coordinator_args(tmp_path / "run", "tcp://127.0.0.1:*"))
        endpoint = procs.wait_for("coordinator", r"listening at (tcp://127\.0\.0\.1:\d+)", 90).group(1)
        workers = [f"worker{r}" for r in range(2)]
        for r, name in enumerate(workers):
            procs.start(name, _worker_args(endpoint, r, tmp_path / f"host{r}"))
        _finish(procs, workers)
        assert trace(tmp_path / "run") == reference
        # each "host" keeps its own peer's checkpoint; the coordinator the manifest
        for r in range(2):
            assert (tmp_path / f"host{r}" / "checkpoints" / f"step_{STEPS:08d}" / f"peer{r}.pt").is_file()
        assert (tmp_path / "run" / "checkpoints" / f"step_{STEPS:08d}" / "manifest.json").is_file()
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))


# --------------------------------------------------------------------------------------------------
# Two network namespaces, "head" (the coordinator) and "hosts" (the workers), one veth link between
# them; the addresses exist only inside the namespaces.

HEAD_IP, HOSTS_IP, PORT = "10.213.0.1", "10.213.0.2", 5555


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


def _cannot(reason: str):
    """Skip where namespaces cannot be made; in CI as root (CI=true) they must be: fail instead."""
    if os.environ.get("CI", "").lower() == "true" and os.geteuid() == 0:
        pytest.fail(f"CI runs as root, so this test must run: {reason}")
    pytest.skip(f"ip netns not permitted here: {reason}")


@pytest.fixture
def namespaces():
    if shutil.which("ip") is None:
        _cannot("the `ip` command (iproute2) is not installed")
    tag = uuid.uuid4().hex[:6]
    head, hosts = f"coteach-{tag}-head", f"coteach-{tag}-hosts"
    made = []
    try:
        for ns in (head, hosts):
            res = _ip("netns", "add", ns)
            if res.returncode != 0:
                _cannot(str(res.stderr.strip() or res.returncode))
            made.append(ns)
        va, vb = f"ct{tag}a", f"ct{tag}b"
        for args in (("-n", head, "link", "add", va, "type", "veth", "peer", "name", vb, "netns", hosts),
                     ("-n", head, "addr", "add", f"{HEAD_IP}/24", "dev", va),
                     ("-n", hosts, "addr", "add", f"{HOSTS_IP}/24", "dev", vb),
                     ("-n", head, "link", "set", va, "up"), ("-n", hosts, "link", "set", vb, "up"),
                     ("-n", head, "link", "set", "lo", "up"), ("-n", hosts, "link", "set", "lo", "up")):
            res = _ip(*args)
            if res.returncode != 0:
                _cannot(f"`ip {' '.join(args)}`: {res.stderr.strip()}")
        yield head, hosts
    finally:
        for ns in made:
            pids = _ip("netns", "pids", ns).stdout.split()
            for pid in pids:  # normally none: the test kills its processes first
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns)  # also removes the veth pair
        assert not [ns for ns in made if ns in _ip("netns", "list").stdout], "a test namespace was left"


def test_across_network_namespaces_with_curve_equals_the_ipc_launch(tmp_path, reference, namespaces):
    head, hosts = namespaces
    keys = generate_keys(tmp_path / "keys", 2)
    # what would be copied to each worker host: its own key pair and the coordinator's public key
    host_keys = []
    for r in range(2):
        d = tmp_path / f"host{r}" / "keys"
        d.mkdir(parents=True, mode=0o700)
        for name in ("coordinator.key", f"peer{r}.key_secret"):
            shutil.copy2(keys / name, d / name)
        host_keys.append(d)
    procs = Procs(tmp_path / "logs")
    try:
        procs.start("coordinator",
                    _coordinator_args(tmp_path / "run", f"tcp://{HEAD_IP}:{PORT}", "--set", "runtime.curve=true",
                                      "--set", f"runtime.keys_dir={keys}"),
                    prefix=["ip", "netns", "exec", head])
        procs.wait_for("coordinator", rf"listening at tcp://{HEAD_IP.replace('.', '[.]')}:{PORT} \(CURVE", 90)
        workers = [f"worker{r}" for r in range(2)]
        for r, name in enumerate(workers):  # --rank omitted: the folder holds one key, the key decides
            procs.start(name, _worker_args(f"tcp://{HEAD_IP}:{PORT}", None, tmp_path / f"host{r}",
                                           "--keys", str(host_keys[r])),
                        prefix=["ip", "netns", "exec", hosts])
        _finish(procs, workers)
        assert trace(tmp_path / "run") == reference
        # HEAD_IP exists only in the head namespace: the workers reached it over the veth link
        assert procs.log("coordinator").count("joined") == 2
        for r in range(2):  # each host's key gave it its rank
            assert f"coteach peer {r}:" in procs.log(f"worker{r}")
        assert _ip("netns", "pids", head).stdout.split() == []
        assert _ip("netns", "pids", hosts).stdout.split() == []
    finally:
        procs.kill_all()
    assert_none_left(str(tmp_path))
    assert processes_mentioning(str(tmp_path)) == []
