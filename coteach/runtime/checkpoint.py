"""Consistent checkpoints: per-peer state files and a manifest committed last.

Layout of a run folder::

    RUN/checkpoints/step_00000100/peer0.pt, peer1.pt, ...   (each written tmp -> fsync -> rename)
    RUN/checkpoints/step_00000100/manifest.json            (written after every peer file is in)
    RUN/checkpoints/latest.json                            (a copy of the newest manifest)

A checkpoint at step ``s`` means ``s`` steps are done; a resumed run continues with step ``s``.
Only files listed in a manifest, with matching sha256, are ever loaded.
"""
from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, TypeVar

T = TypeVar("T")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or does not belong to this run; the message says which."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fsync_dir(path: Path) -> None:
    dfd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def make_dirs(path: str | os.PathLike) -> None:
    """``mkdir -p`` that survives a crash: every folder it creates is fsynced into its parent."""
    path = Path(path)
    missing = []
    while not path.exists():
        missing.append(path)
        if path.parent == path:
            break
        path = path.parent
    for folder in reversed(missing):
        try:
            folder.mkdir()
        except FileExistsError:  # made meanwhile by another process (another peer of the host)
            pass
        _fsync_dir(folder.parent)


#: How long a checkpoint file operation waits out a full descriptor table (EMFILE) before it gives up.
DESCRIPTOR_WAIT_S = 30.0


def waiting_for_descriptors(operation: Callable[[], T], what: str) -> T:
    """``operation()``, tried again while the process (EMFILE) or the host (ENFILE) has no descriptor
    left, for up to DESCRIPTOR_WAIT_S: descriptors held by a burst of connections come back (the wire
    guard closes idle ones), and a checkpoint must not be lost to them. Then one CheckpointError."""
    deadline = time.monotonic() + DESCRIPTOR_WAIT_S
    pause = 0.05
    while True:
        try:
            return operation()
        except OSError as exc:
            if exc.errno not in (errno.EMFILE, errno.ENFILE) or time.monotonic() > deadline:
                if exc.errno in (errno.EMFILE, errno.ENFILE):
                    raise CheckpointError(f"{what}: no file descriptor free for {DESCRIPTOR_WAIT_S:.0f} s "
                                          f"({exc.strerror}); raise the limit (ulimit -n)") from None
                raise
            time.sleep(pause)
            pause = min(0.5, pause * 2)


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync, rename, fsync dir
    (and every folder made for it, into its parent); waits out a full descriptor table."""
    waiting_for_descriptors(lambda: _atomic_write(Path(path), data), str(path))


def _atomic_write(path: Path, data: bytes) -> None:
    make_dirs(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def step_dir(run_dir: str | os.PathLike, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}"


def save_state(path: str | os.PathLike, state: Mapping[str, Any]) -> str:
    """Serialise a peer state with torch.save, write it atomically, return its sha256."""
    import torch  # here, so that reading metrics or manifests does not load torch

    buf = io.BytesIO()
    torch.save(dict(state), buf)
    data = buf.getvalue()
    atomic_write(path, data)
    return sha256_bytes(data)


def load_state(path: str | os.PathLike, sha256: str | None = None) -> dict[str, Any]:
    """Load a state file (tensors and plain data only: ``weights_only=True``), checking its hash."""
    try:
        data = waiting_for_descriptors(Path(path).read_bytes, str(path))
    except FileNotFoundError:
        raise CheckpointError(f"{path}: checkpoint file not found") from None
    if sha256 is not None and sha256_bytes(data) != sha256:
        raise CheckpointError(f"{path}: sha256 does not match the manifest (file corrupt or replaced)")
    import torch

    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any decoding failure means a bad file
        raise CheckpointError(f"{path}: not a coteach checkpoint ({type(exc).__name__})") from None


_SAFE_FILE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")
_SHA256 = re.compile(r"[0-9a-f]{64}")


def _int(v: Any) -> int:
    if type(v) is not int:
        raise TypeError(f"expected an integer, got {str(v)[:40]!r}")
    return v


def _str(v: Any) -> str:
    if type(v) is not str:
        raise TypeError(f"expected a string, got {str(v)[:40]!r}")
    return v


@dataclass
class PeerFile:
    rank: int
    file: str  # relative to the step folder
    sha256: str


@dataclass
class Manifest:
    run_id: str
    step: int
    task: str
    config_hash: str
    topology: str
    peers: list[PeerFile]

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    @staticmethod
    def from_json(text: str, where: str) -> "Manifest":
        """Parse and validate a manifest (see :meth:`validate`)."""
        try:
            raw = json.loads(text)
            peers = [PeerFile(_int(p["rank"]), _str(p["file"]), _str(p["sha256"])) for p in raw["peers"]]
            manifest = Manifest(_str(raw["run_id"]), _int(raw["step"]), _str(raw["task"]),
                                _str(raw["config_hash"]), _str(raw["topology"]), peers)
        except (ValueError, KeyError, TypeError) as exc:
            raise CheckpointError(f"{where}: malformed manifest ({exc})") from None
        manifest.validate(where)
        return manifest

    def validate(self, where: str, peers: int | None = None) -> None:
        """Every rank 0..n-1 listed once (n = ``peers`` if given), every file a plain name inside the
        step folder, every hash a sha256; else a CheckpointError naming ``where``."""
        if self.step < 0:
            raise CheckpointError(f"{where}: manifest step {self.step} is negative")
        ranks = sorted(p.rank for p in self.peers)
        n = len(self.peers) if peers is None else peers
        if ranks != list(range(n)):
            raise CheckpointError(f"{where}: manifest lists ranks {ranks[:16]}, expected every rank of "
                                  f"0..{n - 1} exactly once")
        for p in self.peers:
            if _SAFE_FILE.fullmatch(p.file) is None:
                raise CheckpointError(f"{where}: manifest names an unsafe file {p.file[:80]!r} for rank "
                                      f"{p.rank} (a plain file name inside the step folder is expected)")
            if _SHA256.fullmatch(p.sha256) is None:
                raise CheckpointError(f"{where}: manifest's sha256 for rank {p.rank} is not a sha256")

    def peer_path(self, run_dir: str | os.PathLike, rank: int) -> Path:
        for p in self.peers:
            if p.rank == rank:
                if _SAFE_FILE.fullmatch(p.file) is None:
                    raise CheckpointError(f"manifest names an unsafe file {p.file[:80]!r}")
                return step_dir(run_dir, self.step) / p.file
        raise CheckpointError(f"manifest of step {self.step} has no peer {rank}")

    def load_peer(self, run_dir: str | os.PathLike, rank: int) -> dict[str, Any]:
        entry = next(p for p in self.peers if p.rank == rank)
        return load_state(self.peer_path(run_dir, rank), entry.sha256)


def commit_manifest(run_dir: str | os.PathLike, manifest: Manifest) -> Path:
    """Write the step's manifest, then ``latest.json``; call only after every peer file is written."""
    text = manifest.to_json().encode()
    path = step_dir(run_dir, manifest.step) / "manifest.json"
    atomic_write(path, text)
    atomic_write(Path(run_dir) / "checkpoints" / "latest.json", text)
    return path


def committed_step(run_dir: str | os.PathLike) -> int | None:
    """The step of the newest committed checkpoint, or None (no or an unreadable ``latest.json``)."""
    try:
        return read_latest(run_dir).step
    except CheckpointError:
        return None


def read_latest(run_dir: str | os.PathLike) -> Manifest:
    """The newest committed checkpoint of a run folder (validated: see :meth:`Manifest.validate`)."""
    path = Path(run_dir) / "checkpoints" / "latest.json"
    if not path.exists():
        raise CheckpointError(f"{run_dir}: no committed checkpoint (expected {path})")
    text = waiting_for_descriptors(lambda: path.read_text(encoding="utf-8"), str(path))
    return Manifest.from_json(text, str(path))
