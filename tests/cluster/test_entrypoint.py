"""docker/entrypoint.py: the command each environment maps to (dry runs), the staged keys (and that
no copy of them outlives a run, a dry run or a refusal), the rank locks, one-line errors, the
healthcheck, the in-place restart of a worker, signals (also between two incarnations of a worker), and
a real run of a coordinator and two workers started by it (CURVE, a fault the run recovers from)."""
from __future__ import annotations

import fcntl
import os
import pwd
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from coteach.runtime.security import generate_keys, load_allowlist, load_client_keys, load_server_keys
from coteach.runtime.sockets import free_tcp_port
from tests.cluster.entry import (COTEACH, ENTRYPOINT, clean_env, dry, dry_staged, error, leftovers, module, option,
                                 run, sets)
from tests.launcher.procs import Procs


@pytest.fixture()
def keys(tmp_path) -> Path:
    return generate_keys(tmp_path / "keys", 2)


def flat_secret(keys: Path, folder: Path, names: list[str], mode: int = 0o644) -> Path:
    """Key files side by side with a Secret's mode, as Kubernetes mounts them (no allowed/ folder)."""
    folder.mkdir()
    for name in names:
        src = keys / "allowed" / name if name.endswith(".key") and name.startswith("peer") else keys / name
        shutil.copy(src, folder / name)
        os.chmod(folder / name, mode)
    return folder


def test_coordinator_defaults(tmp_path):
    assert dry(tmp_path, "coordinator") == [*COTEACH, "coordinator", "--config", "demo.yaml", "--run-dir", "/work/run",
                                            "--peers", "2", "--bind", "tcp://0.0.0.0:5555", "--no-live"]
    assert dry(tmp_path, COTEACH_ROLE="coordinator") == dry(tmp_path, "coordinator")  # the role from the env


def test_coordinator_from_every_variable(tmp_path):
    cmd = dry(tmp_path, "coordinator", COTEACH_CONFIG="kitti.yaml", COTEACH_PEERS="4", COTEACH_PORT="6000",
              COTEACH_RUN_DIR=str(tmp_path / "run"), COTEACH_STEPS="10", COTEACH_INSECURE="1",
              COTEACH_SET="schedule.epochs=3; model.channels=[16, 32]\nruntime.checkpoint_every=5\n")
    assert option(cmd, "--config") == "kitti.yaml" and option(cmd, "--peers") == "4"
    assert option(cmd, "--bind") == "tcp://0.0.0.0:6000" and option(cmd, "--steps") == "10"
    assert option(cmd, "--run-dir") == str(tmp_path / "run") and "--insecure" in cmd
    assert sets(cmd) == ["schedule.epochs=3", "model.channels=[16, 32]", "runtime.checkpoint_every=5"]
    assert option(dry(tmp_path, "coordinator", COTEACH_BIND="tcp://10.0.0.1:7000"), "--bind") == "tcp://10.0.0.1:7000"


def test_a_coordinator_resumes_the_run_in_its_folder(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text("{}")
    cmd = dry(tmp_path, "coordinator", COTEACH_RUN_DIR=str(run_dir), COTEACH_CONFIG="demo.yaml")
    assert option(cmd, "--resume") == str(run_dir) and "--config" not in cmd and "--run-dir" not in cmd


def _staged(cmd: list[str]) -> Path:
    if "--keys" in cmd:
        return Path(option(cmd, "--keys"))
    (item,) = [s for s in sets(cmd) if s.startswith("runtime.keys_dir=")]
    return Path(item.split("=", 1)[1])


def _private(folder: Path) -> None:
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for path in folder.rglob("*.key_secret"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path


def test_coordinator_keys_are_staged_privately(tmp_path, keys, monkeypatch):
    def check(staged: Path) -> None:
        assert staged.parent == tmp_path and staged != keys
        _private(staged)
        assert load_server_keys(staged).public == load_server_keys(keys).public
        assert load_allowlist(staged).for_peers(2).keys == load_allowlist(keys).for_peers(2).keys
        assert not list(staged.glob("peer*.key_secret"))  # the coordinator gets no peer's secret

    cmd, _ = dry_staged(monkeypatch, tmp_path, check, "coordinator", COTEACH_KEYS=str(keys))
    assert "runtime.curve=true" in sets(cmd) and "--insecure" not in cmd
    assert _staged(cmd).parent == tmp_path


def test_a_flat_secret_of_any_mode_works_for_both_roles(tmp_path, keys, monkeypatch):
    coord = flat_secret(keys, tmp_path / "coordinator-secret", ["coordinator.key_secret", "coordinator.key",
                                                                 "peer0.key", "peer1.key"])

    def check_coordinator(staged: Path) -> None:
        _private(staged)
        assert load_allowlist(staged).for_peers(2).keys == load_allowlist(keys).for_peers(2).keys

    dry_staged(monkeypatch, tmp_path, check_coordinator, "coordinator", COTEACH_KEYS=str(coord))
    peers = flat_secret(keys, tmp_path / "peer-secret", ["coordinator.key", "peer0.key_secret", "peer1.key_secret"])

    def check_worker(staged: Path) -> None:
        _private(staged)
        assert sorted(p.name for p in staged.iterdir()) == ["coordinator.key", "peer1.key_secret"]
        mine = load_client_keys(staged, 1)
        assert mine.public == load_client_keys(keys, 1).public and mine.server_public == load_server_keys(keys).public

    cmd, _ = dry_staged(monkeypatch, tmp_path, check_worker, "worker", COTEACH_KEYS=str(peers),
                        JOB_COMPLETION_INDEX="1")
    assert option(cmd, "--rank") == "1"


def test_a_dry_run_leaves_no_copy_of_the_keys(tmp_path, keys):
    for role, variables in (("coordinator", {}), ("worker", dict(COTEACH_RANK="1"))):
        cmd = dry(tmp_path, role, COTEACH_KEYS=str(keys), **variables)
        staged = _staged(cmd)
        assert staged.parent == tmp_path and not staged.exists(), cmd  # staged in TMPDIR, then removed
    assert leftovers(tmp_path) == []


def test_a_failing_stage_leaves_no_half_filled_folder(tmp_path, keys, monkeypatch):
    entry = module()
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    lonely = flat_secret(keys, tmp_path / "lonely", ["coordinator.key_secret"])  # copied, then no allow-list
    peer0 = flat_secret(keys, tmp_path / "peer0", ["coordinator.key", "peer0.key_secret"])
    for source, role, rank, says in ((lonely, "coordinator", None, "no peer<i>.key public keys"),
                                     (peer0, "coordinator", None, "no coordinator.key_secret"),
                                     (peer0, "worker", 1, "no peer1.key_secret"),
                                     (peer0, "worker", None, "needs its rank")):
        with pytest.raises(entry.EntryError, match=re.escape(says)):
            entry.stage_keys(str(source), role, rank, 2)
        assert list(temp.iterdir()) == [], (role, says)
    copies = []
    real_copy = entry._copy

    def copy_then_fail(src: Path, dst: Path, mode: int) -> None:  # the disk fills up after the secret
        if copies:
            raise OSError(28, "No space left on device")
        real_copy(src, dst, mode)
        copies.append(dst)

    monkeypatch.setattr(entry, "_copy", copy_then_fail)
    with pytest.raises(OSError, match="No space left"):
        entry.stage_keys(str(keys), "worker", 0, 2)
    assert [p.name for p in copies] == ["peer0.key_secret"] and list(temp.iterdir()) == []


def test_worker_defaults_and_variables(tmp_path):
    assert dry(tmp_path, "worker") == [*COTEACH, "worker", "--connect", "tcp://coordinator:5555", "--task", "flow",
                                       "--run-dir", "/work/peer"]  # no rank: the coordinator picks one
    cmd = dry(tmp_path, COTEACH_ROLE="worker", COTEACH_COORDINATOR="coteach-coordinator", COTEACH_PORT="6000",
              COTEACH_TASK="toy", COTEACH_RUN_DIR="/scratch", COTEACH_RANK="3", JOB_COMPLETION_INDEX="1",
              COTEACH_JOIN_TIMEOUT="600", COTEACH_HEARTBEAT_IVL="0.5", COTEACH_HEARTBEAT_TIMEOUT="10")
    assert cmd == [*COTEACH, "worker", "--connect", "tcp://coteach-coordinator:6000", "--task", "toy",
                   "--run-dir", "/scratch", "--rank", "3", "--join-timeout", "600", "--heartbeat-ivl", "0.5",
                   "--heartbeat-timeout", "10"]  # COTEACH_RANK wins over the Job's index
    assert option(dry(tmp_path, "worker", JOB_COMPLETION_INDEX="1"), "--rank") == "1"
    assert option(dry(tmp_path, "worker", COTEACH_CONNECT="tcp://head:7"), "--connect") == "tcp://head:7"


def test_rank_auto_takes_the_first_free_lock(tmp_path):
    ranks = tmp_path / "ranks"
    env = dict(COTEACH_RANK="auto", COTEACH_PEERS="3", COTEACH_RANK_DIR=str(ranks))
    assert option(dry(tmp_path, "worker", **env), "--rank") == "0"  # a dry run's lock ends with it
    held = []
    try:
        for rank in (0, 2):  # another container holds ranks 0 and 2
            fd = os.open(ranks / f"rank{rank}.lock", os.O_RDWR | os.O_CREAT)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held.append(fd)
        assert option(dry(tmp_path, "worker", **env), "--rank") == "1"
        fd = os.open(ranks / "rank1.lock", os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.append(fd)
        assert "all 3 ranks" in error(tmp_path, "worker", **env)
    finally:
        for fd in held:
            os.close(fd)
    assert option(dry(tmp_path, "worker", **env), "--rank") == "0"  # released with their holder


def test_links_in_the_rank_folder_are_never_followed(tmp_path):
    """Root would otherwise create (O_CREAT) or open wherever a planted link points."""
    entry = module()
    target = tmp_path / "elsewhere"
    target.mkdir()
    ranks = tmp_path / "ranks"
    ranks.mkdir()
    (ranks / "rank0.lock").symlink_to(target / "made-by-root")
    with pytest.raises(entry.EntryError, match=r"rank0.lock: a symbolic link, not a lock file; remove it"):
        entry.claim_rank(str(ranks), 2)
    linked = tmp_path / "linked-ranks"
    linked.symlink_to(target, target_is_directory=True)
    with pytest.raises(entry.EntryError, match=r"COTEACH_RANK_DIR=.*linked-ranks: a symbolic link; set COTEACH_RANK"):
        entry.claim_rank(str(linked), 2)
    assert list(target.iterdir()) == []  # nothing made through either link
    fifo = tmp_path / "fifo-ranks"
    fifo.mkdir()
    os.mkfifo(fifo / "rank0.lock")
    with pytest.raises(entry.EntryError, match="rank0.lock: not a plain file"):
        entry.claim_rank(str(fifo), 2)  # and never blocks on it
    assert "a symbolic link" in error(tmp_path, "worker", COTEACH_RANK="auto", COTEACH_PEERS="2",
                                      COTEACH_RANK_DIR=str(linked))  # one line from the entrypoint


def test_folders_and_staged_keys_are_handed_over_without_following_links(tmp_path, monkeypatch):
    entry = module()
    me = pwd.getpwuid(os.getuid())
    outside = tmp_path / "outside"
    outside.mkdir()
    linked = tmp_path / "run-link"
    linked.symlink_to(outside, target_is_directory=True)
    with pytest.raises(entry.EntryError, match=r"COTEACH_RUN_DIR=.*run-link: a symbolic link"):
        entry._hand_over({"COTEACH_RUN_DIR": linked}, me)
    entry._hand_over({"COTEACH_RUN_DIR": tmp_path / "fresh" / "run"}, me)
    assert (tmp_path / "fresh" / "run").is_dir()
    staged = tmp_path / "staged"
    (staged / "allowed").mkdir(parents=True)
    (staged / "coordinator.key").write_text("k")
    (staged / "allowed" / "peer0.key").symlink_to(outside / "secret")
    (staged / "linked").symlink_to(outside, target_is_directory=True)
    calls: list[tuple[str, bool]] = []
    chown = os.chown

    def recorded(path, uid, gid, *, follow_symlinks=True):
        calls.append((os.path.basename(path), follow_symlinks))
        chown(path, uid, gid, follow_symlinks=follow_symlinks)

    monkeypatch.setattr(os, "chown", recorded)
    entry._chown_tree(staged, me)
    assert sorted(calls) == sorted((name, False) for name in ("staged", "allowed", "coordinator.key", "peer0.key",
                                                               "linked"))


@pytest.mark.skipif(os.getuid() != 0, reason="switching to another user needs root")
def test_a_root_entrypoint_claims_its_rank_as_the_user(tmp_path):
    entry = module()
    nobody = pwd.getpwnam("nobody")
    shared = Path(tempfile.mkdtemp(dir="/tmp"))  # a folder nobody can reach (tmp_path's parents are 0700)
    try:
        os.chmod(shared, 0o755)
        rank, fd = entry.claim_rank(str(shared / "ranks"), 2, nobody)
        os.close(fd)
        assert rank == 0 and os.geteuid() == 0 and os.getegid() == 0  # root's back
        assert {(shared / "ranks").stat().st_uid, (shared / "ranks" / "rank0.lock").stat().st_uid} == {nobody.pw_uid}
    finally:
        shutil.rmtree(shared)


@pytest.mark.parametrize("role, variables, says", [
    ("coordinator", dict(COTEACH_PEERS="two"), "COTEACH_PEERS='two': expected a whole number"),
    ("coordinator", dict(COTEACH_PEERS="0"), "COTEACH_PEERS='0': expected at least 1"),
    ("coordinator", dict(COTEACH_PORT="70000"), "COTEACH_PORT=70000: expected a TCP port"),
    ("coordinator", dict(COTEACH_STEPS="-1"), "COTEACH_STEPS='-1'"),
    ("coordinator", dict(COTEACH_SET="schedule.epochs"), "COTEACH_SET: 'schedule.epochs' is not SECTION.KEY=VALUE"),
    ("coordinator", dict(COTEACH_INSECURE="maybe"), "COTEACH_INSECURE='maybe': expected 1 or 0"),
    ("coordinator", dict(COTEACH_KEYS="/nonexistent/keys"), "COTEACH_KEYS=/nonexistent/keys: not a folder"),
    ("worker", dict(COTEACH_RANK="auto"), "COTEACH_RANK=auto needs COTEACH_PEERS"),
    ("worker", dict(COTEACH_RANK="first"), "COTEACH_RANK='first': expected a whole number"),
    ("worker", dict(COTEACH_RANK="2", COTEACH_PEERS="2"), "rank 2 (from COTEACH_RANK) is outside 0..1"),
    ("worker", dict(COTEACH_HEARTBEAT_IVL="-1"), "COTEACH_HEARTBEAT_IVL='-1': expected a positive number"),
    ("worker", dict(COTEACH_USER="no-such-user"), None),
])
def test_bad_variables_are_one_line_errors(tmp_path, role, variables, says):
    if says is None:  # COTEACH_USER matters only to a root entrypoint
        if os.getuid() == 0:
            assert "COTEACH_USER=no-such-user: no such user" in error(tmp_path, role, **variables)
        else:
            assert dry(tmp_path, role, **variables)[3] == role
        return
    assert says in error(tmp_path, role, **variables)


def test_key_folders_missing_a_file_are_one_line_errors(tmp_path, keys):
    # error() also checks that no staged folder is left, here and for a variable refused after staging
    assert "COTEACH_SET: 'schedule.epochs'" in error(tmp_path, "coordinator", COTEACH_KEYS=str(keys),
                                                     COTEACH_SET="schedule.epochs")
    peers = flat_secret(keys, tmp_path / "peer-secret", ["coordinator.key", "peer0.key_secret"])
    assert "no peer1.key_secret" in error(tmp_path, "worker", COTEACH_KEYS=str(peers), COTEACH_RANK="1")
    assert "needs its rank" in error(tmp_path, "worker", COTEACH_KEYS=str(peers))
    assert "no coordinator.key_secret" in error(tmp_path, "coordinator", COTEACH_KEYS=str(peers))
    lonely = flat_secret(keys, tmp_path / "lonely", ["coordinator.key_secret"])
    assert "no peer<i>.key public keys" in error(tmp_path, "coordinator", COTEACH_KEYS=str(lonely))
    assert "no role" in error(tmp_path)


def test_root_hands_the_keys_to_the_user_coteach_runs_as(tmp_path, keys, monkeypatch):
    # not root: coteach runs as this user, who owns the copies
    want = pwd.getpwnam("nobody").pw_uid if os.getuid() == 0 else os.getuid()

    def check(staged: Path) -> None:
        assert {p.stat().st_uid for p in [staged, *staged.rglob("*")]} == {want}

    _, err = dry_staged(monkeypatch, tmp_path, check, "coordinator", COTEACH_KEYS=str(keys), COTEACH_USER="nobody")
    assert ("dry run as nobody" if os.getuid() == 0 else "dry run, not started") in err


def test_any_other_argument_runs_that_coteach_command(tmp_path):
    assert dry(tmp_path, "keys", "generate", "/out/keys", "--peers", "4") == [*COTEACH, "keys", "generate",
                                                                              "/out/keys", "--peers", "4"]
    done = run(tmp_path, "configs", timeout=120)
    assert done.returncode == 0, done.stderr
    assert "demo.yaml" in done.stdout and "kitti.yaml" in done.stdout


def test_healthcheck_passes_once_the_port_listens(tmp_path):
    port = free_tcp_port()
    refused = run(tmp_path, "healthcheck", COTEACH_PORT=str(port))
    assert refused.returncode == 1 and f"nothing listens on port {port}" in refused.stderr
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        assert run(tmp_path, "healthcheck", COTEACH_PORT=str(port)).returncode == 0
        assert run(tmp_path, "healthcheck", COTEACH_BIND=f"tcp://0.0.0.0:{port}").returncode == 0


# -- supervising coteach -----------------------------------------------------------------------------

FAKE_WORKER = """
import sys
from pathlib import Path
count = Path(sys.argv[1])
n = int(count.read_text()) + 1 if count.exists() else 1
count.write_text(str(n))
reasons = sys.argv[2].split(",")
reason = reasons[min(n, len(reasons)) - 1]
print(f"coteach peer 0: stopped by the coordinator ({reason})", file=sys.stderr, flush=True)
sys.exit(int(sys.argv[3]) if n == len(reasons) else 0)
"""


@pytest.mark.parametrize("reasons, last_status, runs", [
    ("restart after a fault (peer 1 at step 6: sent teaching map 'occ' with NaN),run finished", 0, 2),
    ("restart after a fault (peer 1 at step 6: x),restart after a fault (peer 0 at step 9: y),run finished", 0, 3),
    ("run finished", 0, 1),
    ("giving up: peer 1 at step 3: process exited with status 1", 0, 1),
    ("restart after a fault (x)", 3, 1),  # not stopped: the worker exited 3 (coordinator lost)
])
def test_a_worker_stopped_for_a_restart_starts_again_in_place(tmp_path, capfd, reasons, last_status, runs):
    entry = module()
    count = tmp_path / "count"
    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    status = entry.supervise([sys.executable, "-c", FAKE_WORKER, str(count), reasons, str(last_status)], None,
                             "worker")
    assert status == last_status and int(count.read_text()) == runs
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == handlers  # given back
    err = capfd.readouterr().err
    assert err.count("stopped by the coordinator") == runs  # the worker's stderr passes through
    assert err.count("starting the worker again") == runs - 1


def test_coteach_runs_as_the_user_a_root_entrypoint_names(tmp_path, capfd, monkeypatch):
    entry = module()
    monkeypatch.setenv("COTEACH_USER", "nobody")
    user = entry.run_as()
    if os.getuid() == 0:
        assert user is not None and user.pw_name == "nobody"
        want = user.pw_uid
    else:  # not root: coteach runs as this process's user
        assert user is None
        want = os.getuid()
    assert entry.supervise(["id", "-u"], user, "command") == 0
    assert capfd.readouterr().out.strip() == str(want)
    if user is not None:  # a command the user cannot start: one line (exit 2 from main)
        with pytest.raises(entry.EntryError, match="cannot start /nonexistent/python as nobody"):
            entry.supervise(["/nonexistent/python"], user, "command")


TRAP = """
import signal, sys, time
from pathlib import Path
def got(sig, _):
    Path(sys.argv[1]).write_text(signal.Signals(sig).name)
    sys.exit(130)
signal.signal(signal.SIGINT, got)
signal.signal(signal.SIGTERM, got)
Path(sys.argv[1] + ".ready").write_text("")
time.sleep(120)
"""

DRIVER = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("e", sys.argv[1])
e = importlib.util.module_from_spec(spec); spec.loader.exec_module(e)
sys.exit(e.supervise([sys.executable, "-c", sys.argv[2], sys.argv[3]], None, sys.argv[4]))
"""


@pytest.mark.parametrize("role, received", [("coordinator", "SIGINT"), ("launch", "SIGINT"), ("worker", "SIGTERM")])
def test_sigterm_reaches_coteach_as_sigint_except_for_a_worker(tmp_path, role, received):
    marker = tmp_path / "signal"
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(ENTRYPOINT), TRAP, str(marker), role],
                            env=clean_env(tmp_path), start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not Path(str(marker) + ".ready").exists():
            assert time.monotonic() < deadline and proc.poll() is None, "the child did not start"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 130
        assert marker.read_text() == received
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


GAP_DRIVER = """
import importlib.util, os, signal, sys
spec = importlib.util.spec_from_file_location("e", sys.argv[1])
e = importlib.util.module_from_spec(spec); spec.loader.exec_module(e)
def between():  # the first worker has exited (stopped for a restart), the next one has not started
    os.kill(os.getpid(), getattr(signal, sys.argv[5]))  # CPython runs the handler before os.kill returns
sys.exit(e.supervise([sys.executable, "-c", sys.argv[2], sys.argv[3], sys.argv[4], "0"], None, "worker",
                     between=between))
"""


@pytest.mark.parametrize("name, status", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_signal_between_two_incarnations_starts_no_new_worker(tmp_path, name, status):
    """``docker stop`` right after the coordinator stopped the worker for a restart: without a child to
    forward it to, the signal still counts; no worker starts again and the entrypoint exits 128 + N."""
    count = tmp_path / "count"
    reasons = "restart after a fault (peer 1 at step 6: x),run finished"  # a second worker would run and exit 0
    done = subprocess.run([sys.executable, "-c", GAP_DRIVER, str(ENTRYPOINT), FAKE_WORKER, str(count), reasons,
                           name], env=clean_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert done.returncode == status, done.stderr
    assert count.read_text() == "1", done.stderr  # one incarnation only
    assert "starting the worker again" not in done.stderr
    assert f"{name} while the worker restarts; not starting it again" in done.stderr


def test_coteach_dies_with_the_entrypoint(tmp_path):
    marker = tmp_path / "signal"
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, str(ENTRYPOINT), TRAP, str(marker), "worker"],
                            env=clean_env(tmp_path))
    try:
        deadline = time.monotonic() + 60
        while not Path(str(marker) + ".ready").exists():
            assert time.monotonic() < deadline and proc.poll() is None, "the child did not start"
            time.sleep(0.05)
        children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
        assert len(children) == 1
        proc.kill()
        proc.wait(timeout=10)
        deadline = time.monotonic() + 30
        while Path(f"/proc/{children[0]}").exists() and "Z" not in _state(children[0]):
            assert time.monotonic() < deadline, "coteach outlived the entrypoint"
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


# -- a real run --------------------------------------------------------------------------------------

STEPS = 12


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_a_coordinator_and_two_workers_started_by_the_entrypoint_survive_a_fault(tmp_path, keys):
    """CURVE keys from flat secrets, ranks from locks, the toy config by name; peer 1's teaching maps
    turn NaN at step 7: the coordinator restarts the run, each entrypoint starts its worker again in
    place, and the run finishes."""
    port = free_tcp_port()
    timings = "runtime.join_timeout_s=120;runtime.heartbeat_ivl_s=0.5;runtime.heartbeat_timeout_s=10;" \
              "runtime.step_deadline_floor_s=30"
    coordinator = clean_env(
        tmp_path, COTEACH_BIND=f"tcp://127.0.0.1:{port}", COTEACH_CONFIG="toy.yaml", COTEACH_PEERS="2",
        COTEACH_RUN_DIR=str(tmp_path / "run"), COTEACH_STEPS=str(STEPS), PYTHONUNBUFFERED="1",
        COTEACH_KEYS=str(flat_secret(keys, tmp_path / "cs", ["coordinator.key_secret", "peer0.key", "peer1.key"])),
        COTEACH_SET=f"runtime.faults=[nan:1:7];runtime.max_restarts=1;runtime.checkpoint_every=5;{timings}")
    worker = clean_env(
        tmp_path, COTEACH_CONNECT=f"tcp://127.0.0.1:{port}", COTEACH_TASK="toy", COTEACH_PEERS="2",
        COTEACH_RANK="auto", COTEACH_RANK_DIR=str(tmp_path / "ranks"), COTEACH_RUN_DIR=str(tmp_path / "peers"),
        COTEACH_JOIN_TIMEOUT="120", COTEACH_HEARTBEAT_IVL="0.5", COTEACH_HEARTBEAT_TIMEOUT="10", PYTHONUNBUFFERED="1",
        COTEACH_KEYS=str(flat_secret(keys, tmp_path / "ps", ["coordinator.key", "peer0.key_secret",
                                                             "peer1.key_secret"])))
    procs = Procs(tmp_path / "logs")
    entry = [sys.executable, str(ENTRYPOINT)]
    try:
        procs.procs["coordinator"] = _start(procs, "coordinator", [*entry, "coordinator"], coordinator, tmp_path)
        procs.wait_for("coordinator", r"listening at tcp://127\.0\.0\.1", 120)
        for name in ("worker-a", "worker-b"):
            procs.procs[name] = _start(procs, name, [*entry, "worker"], worker, tmp_path)
        assert procs.wait("coordinator", timeout=300) == 0, procs.log("coordinator")[-4000:]
        log = procs.log("coordinator")
        assert f"done after {STEPS} steps" in log and "fault: peer 1 at step 7" in log and "restart 1/1" in log, log[-4000:]
        ranks = set()
        for name in ("worker-a", "worker-b"):
            assert procs.wait(name, timeout=60) == 0, procs.log(name)[-4000:]
            wlog = procs.log(name)
            assert wlog.count("the coordinator restarts the run; starting the worker again (1)") == 1, wlog[-4000:]
            assert "stopped by the coordinator (run finished)" in wlog
            ranks |= {line.split()[2].rstrip(":") for line in wlog.splitlines()
                      if line.startswith("coteach peer ") and "stopped by the coordinator" in line}
        assert ranks == {"0", "1"}
        final = tmp_path / "peers" / "checkpoints" / f"step_{STEPS:08d}"
        assert (final / "peer0.pt").is_file() and (final / "peer1.pt").is_file()
        assert (tmp_path / "run" / "checkpoints" / f"step_{STEPS:08d}" / "manifest.json").is_file()
        assert not [p for p in tmp_path.glob("coteach-keys-*")]  # the staged keys are removed at the end
    finally:
        procs.kill_all()


def _start(procs: Procs, name: str, args: list[str], env: dict[str, str], cwd: Path) -> subprocess.Popen:
    out = open(procs.log_dir / f"{name}.log", "wb")
    procs._files.append(out)
    return subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=cwd, env=env,
                            start_new_session=True)
