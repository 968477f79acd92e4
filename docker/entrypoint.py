#!/usr/bin/env python3
"""The container entrypoint: maps ``COTEACH_*`` variables to ``coteach coordinator`` / ``coteach worker``.

    entrypoint.py coordinator | worker   (or no argument and COTEACH_ROLE)
    entrypoint.py healthcheck            exit 0 when the coordinator's port accepts connections
    entrypoint.py ARGS...                runs ``coteach ARGS...`` (e.g. ``keys generate /keys --peers 4``)

Variables (docs/cluster.md has the table): COTEACH_PORT (5555), COTEACH_KEYS (a folder of CURVE key
files; unset: no CURVE), COTEACH_INSECURE=1, COTEACH_DRY_RUN=1 (print the command and exit),
COTEACH_USER (started as root: run coteach as this user, default ``coteach`` when it exists);
coordinator: COTEACH_CONFIG (a file or a shipped config's name, default demo.yaml), COTEACH_PEERS (2),
COTEACH_BIND (tcp://0.0.0.0:PORT), COTEACH_RUN_DIR (/work/run; a run already there is resumed),
COTEACH_STEPS, COTEACH_SET (overrides, one per line or separated by ';'); worker: COTEACH_CONNECT
(tcp://COTEACH_COORDINATOR:PORT, COTEACH_COORDINATOR default ``coordinator``), COTEACH_RANK (a number,
or ``auto``: the first rank of 0..COTEACH_PEERS-1 whose lock in COTEACH_RANK_DIR is free; default
$JOB_COMPLETION_INDEX, a Kubernetes Indexed Job's), COTEACH_RUN_DIR (/work/peer), COTEACH_TASK (flow),
COTEACH_JOIN_TIMEOUT, COTEACH_HEARTBEAT_IVL, COTEACH_HEARTBEAT_TIMEOUT.

The key files are copied into a private 0700 folder (secrets 0600, owned by the user coteach runs as),
so a mounted Secret of any mode and layout works: the folder ``coteach keys generate`` writes, or its
files side by side (the allow-list ``allowed/peer<i>.key`` may be flat as ``peer<i>.key``).

The staged folder is removed when the entrypoint ends (a dry run too), or at once when staging fails.

Started as root, the entrypoint stays root only for what needs it: reading the mounted keys (a Secret of
any mode; Kubernetes mounts them through links, which are followed), handing the folders coteach writes
(COTEACH_RUN_DIR, COTEACH_RANK_DIR) to the user, and starting that user's processes (each incarnation of
a worker). It follows no link in ``/work``: each of those folders is opened with ``O_NOFOLLOW`` (a link
there is refused in one line) and handed over through its descriptor (``fchown``); a rank's lock file is
opened with ``O_NOFOLLOW``, a plain file only, under the user's own uid and gid (``seteuid``: what root
would create or open there, the user creates or opens); the staged keys are handed over with ``lchown``.

coteach runs as a child process: SIGTERM (``docker stop``, a deleted pod) reaches the coordinator (and
``coteach launch``) as SIGINT (it finishes the step, checkpoints and stops the peers), a worker as SIGTERM. A worker that the
coordinator stops to restart the run after a fault is started again at once, in the same container,
with the same rank; it exits (with the worker's status) when the run is over or on any other exit.
A SIGTERM or SIGINT once a worker has been stopped for a restart (before the next one runs, where
there is no child to forward it to) starts no new worker: the entrypoint exits 128 + the signal's
number, 143 for SIGTERM, as when the signal ends a running worker.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import pwd
import shlex
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Iterator

from coteach.runtime import protocol

COTEACH = [sys.executable, "-m", "launcher.cli"]
RESTART_REASON = protocol.STOP_RESTART  # how the STOP before a restart after a fault begins
STOP_LINE = protocol.STOPPED_LINE + " ("  # what a worker prints when a STOP ends it, then the reason
MAX_RESTARTS = 1000  # a bound on in-place restarts (the coordinator's runtime.max_restarts is the real one)


class EntryError(Exception):
    """A bad variable or key folder: one line, exit status 2."""


def env(name: str, default: str | None = None) -> str | None:
    value = os.environ.get(name, "").strip()
    return value if value else default


def env_int(name: str, default: int | None = None, low: int = 0) -> int | None:
    value = env(name)
    if value is None:
        return default
    try:
        number = int(value)
    except ValueError:
        raise EntryError(f"{name}={value!r}: expected a whole number") from None
    if number < low:
        raise EntryError(f"{name}={value!r}: expected at least {low}")
    return number


def env_float(name: str) -> str | None:
    value = env(name)
    if value is not None:
        try:
            if float(value) <= 0:
                raise ValueError
        except ValueError:
            raise EntryError(f"{name}={value!r}: expected a positive number of seconds") from None
    return value


def flag(name: str) -> bool:
    value = (env(name) or "0").lower()
    if value not in ("0", "1", "true", "false", "yes", "no"):
        raise EntryError(f"{name}={value!r}: expected 1 or 0")
    return value in ("1", "true", "yes")


def port() -> int:
    number = env_int("COTEACH_PORT", 5555, low=1)
    assert number is not None
    if number > 65535:
        raise EntryError(f"COTEACH_PORT={number}: expected a TCP port, 1..65535")
    return number


def overrides() -> list[str]:
    items = [item.strip() for line in (env("COTEACH_SET") or "").splitlines() for item in line.split(";")]
    out = []
    for item in filter(None, items):
        if "=" not in item:
            raise EntryError(f"COTEACH_SET: {item!r} is not SECTION.KEY=VALUE")
        out += ["--set", item]
    return out


# -- keys --------------------------------------------------------------------------------------------

def _find(folder: Path, *names: str) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def _copy(src: Path, dst: Path, mode: int) -> None:
    try:
        data = src.read_bytes()
    except OSError as exc:
        raise EntryError(f"{src}: cannot read the key file ({exc.strerror}); is the secret mounted readable "
                         f"by uid {os.getuid()}?") from None
    dst.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def stage_keys(source: str, role: str, rank: int | None, peers: int | None) -> Path:
    """A private copy of the key files ``role`` needs (see the module docstring)."""
    src = Path(source)
    if not src.is_dir():
        raise EntryError(f"COTEACH_KEYS={source}: not a folder (mount the keys from `coteach keys generate`)")
    dst = Path(tempfile.mkdtemp(prefix="coteach-keys-"))
    try:
        os.chmod(dst, 0o700)
        _stage(src, dst, source, role, rank)
    except BaseException:
        shutil.rmtree(dst, ignore_errors=True)  # no half-filled copy of a secret left behind
        raise
    return dst


def _stage(src: Path, dst: Path, source: str, role: str, rank: int | None) -> None:
    if role == "coordinator":
        secret = _find(src, "coordinator.key_secret")
        if secret is None:
            raise EntryError(f"COTEACH_KEYS={source}: no coordinator.key_secret (the coordinator's key pair)")
        _copy(secret, dst / "coordinator.key_secret", 0o600)
        if (src / "coordinator.key").is_file():
            _copy(src / "coordinator.key", dst / "coordinator.key", 0o644)
        allowed = src / "allowed" if (src / "allowed").is_dir() else src
        publics = sorted(p for p in allowed.glob("peer*.key") if p.is_file())
        if not publics:
            raise EntryError(f"COTEACH_KEYS={source}: no peer<i>.key public keys (the allow-list), "
                             f"neither in allowed/ nor beside coordinator.key_secret")
        for path in publics:
            _copy(path, dst / "allowed" / path.name, 0o644)
    else:
        if rank is None:
            raise EntryError("a worker with COTEACH_KEYS needs its rank: set COTEACH_RANK (a number or auto), "
                             "or run it as a Kubernetes Indexed Job (JOB_COMPLETION_INDEX)")
        secret = _find(src, f"peer{rank}.key_secret")
        public = _find(src, "coordinator.key")
        if secret is None or public is None:
            missing = f"peer{rank}.key_secret" if secret is None else "coordinator.key"
            raise EntryError(f"COTEACH_KEYS={source}: no {missing} (rank {rank} needs coordinator.key and "
                             f"peer{rank}.key_secret)")
        _copy(secret, dst / secret.name, 0o600)
        _copy(public, dst / "coordinator.key", 0o644)


# -- ranks -------------------------------------------------------------------------------------------

def claim_rank(folder: str, peers: int, user: pwd.struct_passwd | None = None) -> tuple[int, int]:
    """(rank, fd): the first rank whose lock file in ``folder`` no live process holds; the lock lasts
    as long as this process (a restarted container gets a free rank back). With ``user`` (a root
    entrypoint) the folder is handed to that user and the lock files are opened as that user."""
    root = Path(folder)
    dir_fd = open_folder(root, "COTEACH_RANK_DIR")
    try:
        if user is not None:
            _give(dir_fd, user)
        with as_user(user):
            for rank in range(peers):
                fd = _open_lock(dir_fd, root / f"rank{rank}.lock")
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    os.close(fd)
                    continue
                return rank, fd
    finally:
        os.close(dir_fd)
    raise EntryError(f"COTEACH_RANK=auto: all {peers} ranks in {folder} are taken (more peer containers than "
                     f"COTEACH_PEERS={peers}?)")


def _open_lock(dir_fd: int, path: Path) -> int:
    """A rank's lock file (made if missing), never through a link: a lock is a plain file (read-only is
    enough for flock, and lets a user lock a file an older root entrypoint made)."""
    try:
        fd = os.open(path.name, os.O_RDONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644,
                     dir_fd=dir_fd)
    except OSError as exc:
        if os.path.islink(path):
            raise EntryError(f"{path}: a symbolic link, not a lock file; remove it (links in COTEACH_RANK_DIR "
                             f"are never followed)") from None
        raise EntryError(f"{path}: cannot open the rank's lock file ({exc.strerror}); COTEACH_RANK_DIR must be "
                         f"writable by uid {os.geteuid()}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise EntryError(f"{path}: not a plain file; remove it (COTEACH_RANK_DIR holds only rank<i>.lock files)")
    return fd


def worker_rank(peers: int | None, user: pwd.struct_passwd | None = None) -> tuple[int | None, str, int | None]:
    """(rank or None, where it came from, the lock's fd); ``user``: whom a root entrypoint runs coteach as."""
    value = env("COTEACH_RANK")
    if value == "auto":
        if peers is None:
            raise EntryError("COTEACH_RANK=auto needs COTEACH_PEERS (how many ranks there are)")
        rank, fd = claim_rank(env("COTEACH_RANK_DIR", "/work/ranks") or "", peers, user)
        return rank, "auto", fd
    if value is not None:
        return env_int("COTEACH_RANK"), "COTEACH_RANK", None
    if env("JOB_COMPLETION_INDEX") is not None:
        return env_int("JOB_COMPLETION_INDEX"), "JOB_COMPLETION_INDEX", None
    return None, "the coordinator", None


# -- commands ----------------------------------------------------------------------------------------

def coordinator_command() -> tuple[list[str], Path | None]:
    """The coordinator's command and its staged key folder (None without CURVE)."""
    run_dir = env("COTEACH_RUN_DIR", "/work/run") or ""
    peers = env_int("COTEACH_PEERS", 2, low=1)
    bind = env("COTEACH_BIND", f"tcp://0.0.0.0:{port()}") or ""
    resume = (Path(run_dir) / "run.json").is_file()
    cmd = [*COTEACH, "coordinator"]
    if resume:  # a restarted coordinator continues its run (its config is the run's own)
        cmd += ["--resume", run_dir]
    else:
        cmd += ["--config", env("COTEACH_CONFIG", "demo.yaml") or "", "--run-dir", run_dir]
    cmd += ["--peers", str(peers), "--bind", bind, "--no-live"]
    steps = env_int("COTEACH_STEPS", low=1)
    if steps is not None:
        cmd += ["--steps", str(steps)]
    extra = overrides()
    keys = None
    if env("COTEACH_KEYS"):  # staged last: nothing after it refuses the environment
        keys = stage_keys(env("COTEACH_KEYS") or "", "coordinator", None, peers)
        cmd += ["--set", "runtime.curve=true", "--set", f"runtime.keys_dir={keys}"]
    elif flag("COTEACH_INSECURE"):
        cmd += ["--insecure"]
    return cmd + extra, keys


def worker_command(user: pwd.struct_passwd | None = None) -> tuple[list[str], int | None, Path | None]:
    """The worker's command, the fd of its rank lock (None unless COTEACH_RANK=auto) and its staged
    key folder (None without CURVE); ``user``: whom a root entrypoint runs coteach as."""
    peers = env_int("COTEACH_PEERS", low=1)
    rank, origin, fd = worker_rank(peers, user)
    if rank is not None and peers is not None and rank >= peers:
        raise EntryError(f"rank {rank} (from {origin}) is outside 0..{peers - 1} (COTEACH_PEERS={peers})")
    connect = env("COTEACH_CONNECT", f"tcp://{env('COTEACH_COORDINATOR', 'coordinator')}:{port()}") or ""
    cmd = [*COTEACH, "worker", "--connect", connect, "--task", env("COTEACH_TASK", "flow") or "",
           "--run-dir", env("COTEACH_RUN_DIR", "/work/peer") or ""]
    if rank is not None:
        cmd += ["--rank", str(rank)]
    for name, option in (("COTEACH_JOIN_TIMEOUT", "--join-timeout"), ("COTEACH_HEARTBEAT_IVL", "--heartbeat-ivl"),
                         ("COTEACH_HEARTBEAT_TIMEOUT", "--heartbeat-timeout")):
        value = env_float(name)
        if value is not None:
            cmd += [option, value]
    keys = None
    if env("COTEACH_KEYS"):  # staged last: nothing after it refuses the environment
        keys = stage_keys(env("COTEACH_KEYS") or "", "worker", rank, peers)
        cmd += ["--keys", str(keys)]
    return cmd, fd, keys


def run_as() -> pwd.struct_passwd | None:
    """The user coteach runs as when this entrypoint starts as root (None: as this process)."""
    if os.getuid() != 0:
        return None
    name = os.environ.get("COTEACH_USER", "coteach").strip()
    if not name:
        return None
    try:
        return pwd.getpwnam(name)
    except KeyError:
        if "COTEACH_USER" in os.environ:
            raise EntryError(f"COTEACH_USER={name}: no such user") from None
        return None  # outside the image: stay root


def open_folder(path: Path, variable: str) -> int:
    """A descriptor of the folder ``path`` (made, with its parents, if missing), opened with ``O_NOFOLLOW``:
    root never creates or hands over anything through a link at the folder (its parents are the operator's)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileExistsError):
        os.mkdir(path, 0o755)
    try:
        return os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        if os.path.islink(path):
            raise EntryError(f"{variable}={path}: a symbolic link; set {variable} to a real folder (the entrypoint "
                             f"does not follow links there)") from None
        raise EntryError(f"{variable}={path}: not a folder ({exc.strerror})") from None


def _give(fd: int, user: pwd.struct_passwd) -> None:
    """Hand the folder open at ``fd`` to ``user`` (the folder itself: a fresh volume is root's)."""
    if os.fstat(fd).st_uid != user.pw_uid:
        os.fchown(fd, user.pw_uid, user.pw_gid)


@contextlib.contextmanager
def as_user(user: pwd.struct_passwd | None) -> Iterator[None]:
    """Root's effective uid, gid and groups switched to ``user``'s inside (as the child gets them: no extra
    groups), root's back after; nothing changes without a user or when not root."""
    if user is None or os.geteuid() != 0:
        yield
        return
    egid, groups = os.getegid(), os.getgroups()
    try:
        os.setgroups([])
        os.setegid(user.pw_gid)
        os.seteuid(user.pw_uid)
    except OSError as exc:
        raise EntryError(f"cannot act as {user.pw_name} (uid {user.pw_uid}): {exc.strerror}; give the container "
                         f"CAP_SETUID and CAP_SETGID, or start it as that user (--user)") from None
    try:
        yield
    finally:
        os.seteuid(0)
        os.setegid(egid)
        os.setgroups(groups)


def _hand_over(paths: dict[str, Path], user: pwd.struct_passwd) -> None:
    """The folders coteach writes (variable -> folder), made if missing and handed to ``user``."""
    for variable, path in paths.items():
        fd = open_folder(path, variable)
        try:
            _give(fd, user)
        finally:
            os.close(fd)


def _chown_tree(root: Path, user: pwd.struct_passwd) -> None:
    """The staged keys to ``user``: links are changed themselves (lchown), never what they point to."""
    os.chown(root, user.pw_uid, user.pw_gid, follow_symlinks=False)
    for folder, dirs, files in os.walk(root):  # followlinks=False: a linked folder is not entered
        for name in dirs + files:
            os.chown(os.path.join(folder, name), user.pw_uid, user.pw_gid, follow_symlinks=False)


# -- running -----------------------------------------------------------------------------------------

def _die_with_parent_fn():
    """A preexec function: SIGKILL for the child when the entrypoint dies (PR_SET_PDEATHSIG). Loaded
    here: the child, already switched to its user, may not be able to read Python's modules."""
    import ctypes

    prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl

    def die_with_parent() -> None:
        prctl(1, signal.SIGKILL, 0, 0, 0)

    return die_with_parent


class Child:
    """coteach as a child process, stderr passed through and watched for the coordinator's STOP reason."""

    def __init__(self, cmd: list[str], user: pwd.struct_passwd | None, watch: bool):
        self.stop_reason: str | None = None
        kwargs = {}
        if user is not None:
            kwargs = dict(user=user.pw_uid, group=user.pw_gid, extra_groups=[],
                          env=dict(os.environ, HOME=user.pw_dir, USER=user.pw_name))
        try:
            self.proc = subprocess.Popen(cmd, stderr=subprocess.PIPE if watch else None, start_new_session=True,
                                         preexec_fn=_die_with_parent_fn(), **kwargs)
        except OSError as exc:
            who = f" as {user.pw_name}" if user is not None else ""
            raise EntryError(f"cannot start {cmd[0]}{who}: {exc.strerror}") from None
        self.reader = None
        if watch:
            self.reader = threading.Thread(target=self._read, daemon=True)
            self.reader.start()

    def send(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, sig)
            except ProcessLookupError:  # it exited just now
                pass

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in iter(self.proc.stderr.readline, b""):
            sys.stderr.buffer.write(line)
            sys.stderr.buffer.flush()
            text = line.decode(errors="replace")
            if STOP_LINE in text:
                self.stop_reason = text.split(STOP_LINE, 1)[1].rstrip().rstrip(")")

    def wait(self) -> int:
        status = self.proc.wait()
        if self.reader is not None:
            self.reader.join(timeout=10)
        return status if status >= 0 else 128 - status


class Signals:
    """One handler for SIGTERM and SIGINT over every incarnation of the child: it notes the first signal
    (``stopping``: no restart after it) and forwards each, as ``mapping`` says, to the current child; a
    signal that comes while none runs is forwarded to the next one as soon as it runs (``attach``)."""

    def __init__(self, mapping: dict[int, int]):
        self.mapping = mapping
        self.stopping: int | None = None
        self.child: Child | None = None
        self.live = False  # True: self.child runs (or just ended) and gets the signals itself
        self.pending: list[int] = []
        self.saved = {sig: signal.signal(sig, self._on_signal) for sig in mapping}

    def _on_signal(self, sig: int, _frame) -> None:
        if self.stopping is None:
            self.stopping = sig
        if self.live and self.child is not None:
            self.child.send(self.mapping[sig])
        else:
            self.pending.append(sig)

    def attach(self, child: Child) -> None:
        self.child = child
        self.live = True  # from here on the handler forwards; what came before is forwarded now
        pending, self.pending = self.pending, []
        for sig in pending:
            child.send(self.mapping[sig])

    def detach(self) -> None:
        self.live = False

    def restore(self) -> None:
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)


def supervise(cmd: list[str], user: pwd.struct_passwd | None, role: str, between=None) -> int:
    """Run coteach (``role``: coordinator, worker or any other command); a worker stopped for a restart
    of the run starts again at once, unless a signal came (then 128 + its number). ``between`` (tests):
    called once the worker has been stopped for a restart, before the next one starts."""
    mapping = ({signal.SIGTERM: signal.SIGTERM, signal.SIGINT: signal.SIGINT} if role == "worker"
               else {signal.SIGTERM: signal.SIGINT, signal.SIGINT: signal.SIGINT})
    signals = Signals(mapping)
    try:
        for restart in range(MAX_RESTARTS + 1):
            if restart and between is not None:
                between()
            signals.detach()
            if signals.stopping is not None:  # signals from here to attach() go to the next child, if any
                if restart:
                    print(f"coteach-entrypoint: {signal.Signals(signals.stopping).name} while the worker restarts; "
                          f"not starting it again", file=sys.stderr, flush=True)
                return 128 + signals.stopping
            if restart:
                print(f"coteach-entrypoint: the coordinator restarts the run; starting the worker again "
                      f"({restart})", file=sys.stderr, flush=True)
            child = Child(cmd, user, watch=role == "worker")
            signals.attach(child)
            status = child.wait()
            again = (role == "worker" and status == 0 and child.stop_reason is not None
                     and child.stop_reason.startswith(RESTART_REASON))
            if not again:
                return status
        return 1
    finally:
        signals.restore()


def healthcheck() -> int:
    bind = env("COTEACH_BIND", f"tcp://0.0.0.0:{port()}") or ""
    try:
        number = int(bind.rsplit(":", 1)[1])
    except (IndexError, ValueError):
        raise EntryError(f"COTEACH_BIND={bind}: expected tcp://ADDR:PORT") from None
    try:
        with socket.create_connection(("127.0.0.1", number), timeout=3):
            return 0
    except OSError as exc:
        print(f"coteach-entrypoint: healthcheck: nothing listens on port {number} ({exc})", file=sys.stderr)
        return 1


def main(argv: list[str], on_staged=None) -> int:
    """``on_staged`` (tests): called with the staged key folder, ready for coteach, before it is removed."""
    role = argv[0] if argv else env("COTEACH_ROLE")
    if role is None:
        raise EntryError("no role: pass coordinator, worker, healthcheck or a coteach command, or set COTEACH_ROLE")
    if role == "healthcheck":
        return healthcheck()
    user = run_as()
    lock_fd = keys = None
    if role == "coordinator":
        cmd, keys = coordinator_command()
        writable = {"COTEACH_RUN_DIR": Path(env("COTEACH_RUN_DIR", "/work/run") or "")}
    elif role == "worker":
        cmd, lock_fd, keys = worker_command(user)
        writable = {"COTEACH_RUN_DIR": Path(env("COTEACH_RUN_DIR", "/work/peer") or "")}
    elif role in ("--help", "-h", "help"):
        print(__doc__)
        return 0
    else:
        cmd, writable = [*COTEACH, *argv], {}
    try:
        if keys is not None and user is not None:
            _chown_tree(keys, user)
        if keys is not None and on_staged is not None:
            on_staged(keys)
        if flag("COTEACH_DRY_RUN"):
            print(shlex.join(cmd), flush=True)
            who = f" as {user.pw_name}" if user is not None else ""
            print(f"coteach-entrypoint: dry run{who}, not started", file=sys.stderr, flush=True)
            return 0
        if user is not None:
            _hand_over(writable, user)
        return supervise(cmd, user, role)
    finally:
        if lock_fd is not None:
            os.close(lock_fd)
        if keys is not None:  # a dry run's too: the command it printed is not run, its keys not needed
            shutil.rmtree(keys, ignore_errors=True)

if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except EntryError as exc:
        print(f"coteach-entrypoint: error: {exc}", file=sys.stderr)
        sys.exit(2)
