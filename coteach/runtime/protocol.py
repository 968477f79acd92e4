"""The wire protocol between the coordinator (ROUTER) and its peers (DEALER): framing and validation.

This module is the project's protocol reference. It is pure: it turns messages into lists of ZeroMQ
frames and back, and validates everything it receives; the only socket code is in the small helpers
at the end (:func:`send`, :func:`recv`, :func:`recv_routed`), which take the socket as an argument.
No Python object is ever serialised: headers are msgpack maps of plain scalars, arrays are raw
bytes, and nothing received is ever turned into code or arbitrary objects.

Frame layout
============

Every message is a multipart ZeroMQ message (the ROUTER's routing-id frame comes before these and
is not part of the message)::

    frame 0        header: a msgpack map, <= MAX_HEADER_BYTES (4 KiB), always with "type": KIND
    frame 1..n     STEP / MAPS / TEACH only: one frame per array, its raw C-contiguous bytes,
                   little-endian, in the order of the header's "arrays" list
    frame 1        WELCOME only: the run's canonical config YAML, raw utf-8, <= MAX_CONFIG_BYTES

Array-bearing headers carry ``"arrays": [[name, dtype, [d0, d1, ...]], ...]``, with ``name``
matching ``[A-Za-z0-9_][A-Za-z0-9_./-]{0,63}``, ``dtype`` one of :data:`DTYPES` and at most
``MAX_NDIM`` non-negative dims. The frame count is exact: ``1 + len(arrays)`` for those kinds,
2 for WELCOME, 1 for all others.

Messages
========

=========  ============  ==========================================================  ===========
kind       direction     header fields (besides "type")                              frames 1..
=========  ============  ==========================================================  ===========
HELLO      peer -> coord protocol:int, package:str, task:str, config_hash:sha|nil,   --
                         rank:int|nil (a request; see Security), pid:int, host:str,
                         device:str
WELCOME    coord -> peer rank:int, run_id:str, incarnation:int, config_hash:sha      config YAML
REJECT     coord -> peer reason:str, retryable:bool                                  --
STEP       coord -> peer run_id:str, incarnation:int, step:int, epoch:int, R:float,  batch/*,
                         lambda2:float, lr:float, arrays                             theta/*
MAPS       peer -> coord incarnation:int, step:int, arrays                           the peer's
                                                                                     teaching maps
TEACH      coord -> peer incarnation:int, step:int, arrays                           maps it is
                                                                                     taught with
DONE       peer -> coord incarnation:int, step:int, losses:{str: float},             --
                         timings:{str: float}
CKPT       coord -> peer incarnation:int, step:int, path:str                         --
ACK        peer -> coord incarnation:int, step:int, sha256:sha, path:str             --
RESTORE    coord -> peer incarnation:int, step:int, path:str, sha256:sha             --
PING/PONG  either way    seq:int (application heartbeat, optional)                   --
STOP       coord -> peer reason:str                                                  --
ERROR      peer -> coord incarnation:int, step:int (-1: outside a step), message:str --
LEAVE      peer -> coord incarnation:int, step:int (-1: outside a step), signal:int  --
                         (a member was told to stop: SIGTERM or SIGINT; the run stops
                         after the step with a checkpoint, as on the coordinator's own)
=========  ============  ==========================================================  ===========

``sha`` is a lower-case 64-digit sha256 hex string. In :class:`Message` the WELCOME's config frame
appears as the field ``config`` (a str) and STEP's arrays are named ``batch/<name>`` and
``theta/<name>`` (see :func:`step`, :func:`split_step`, :func:`step_spec`).

Validation (what :func:`decode` checks, in order)
=================================================

Frame count bounds; header size; ``msgpack.unpackb`` with ``raw=False, strict_map_key=True``,
no bin and no ext types, bounded str/array/map lengths; the header is a map with str keys; a known
``type`` (and one of ``allowed_kinds``); for HELLO the protocol version, before anything else, so
that a peer of another version gets a clear REJECT; the exact key set; exact field types (an int is
never a bool, a float field must be a float, strings bounded and, for identifiers, of a fixed
alphabet, numbers finite and in range); the array table (names, dtype allow-list, ndim and dims,
declared size bounds); the exact frame count; each frame's byte count ``== prod(shape) * itemsize``;
the names, dtypes and shapes of ``expected_arrays``; WELCOME's config (utf-8, bound, hash).

Dims are capped (each <= ``MAX_DIM``; the element count, zero dims counted as 1, <= ``MAX_ELEMENTS``)
before numpy sees a shape, and any unexpected error inside :func:`decode` becomes a ProtocolError.
A sender that is not a member of the run (a *stranger*) is read with :func:`decode_stranger`: one
frame of at most ``MAX_HELLO_BYTES``, a HELLO or nothing; its arrays are never looked at. Members
outside the MAPS phase are decoded without MAPS among the allowed kinds, so no array table of theirs is
parsed without the task's exact expected shapes either.

Every failure raises :class:`ProtocolError` with a short stable ``code`` (see :data:`ERROR_CODES`)
so that callers can count rejections by code; its reason never echoes more than a few bytes of the
input. :func:`encode` applies the same rules to what it sends, so an invalid message never leaves.

Floats: DONE's ``losses`` may be NaN or infinite (a diverged peer must be able to say so instead
of being dropped as malformed); every other float must be finite.

Decisions
=========

- Zero copy. :func:`encode` returns, for each array, a flat uint8 ``memoryview`` of the array itself
  (copied only when the array is not C-contiguous little-endian of its wire dtype), so that
  ``sock.send_multipart(frames, copy=False)`` hands the memory to ZeroMQ; do not modify an array
  until ZeroMQ is done with it (``track=True`` gives a tracker). :func:`decode` builds arrays with
  ``np.frombuffer`` on the received frames. Decoded arrays are **read-only** views of the frames
  (on inproc they can alias the sender's own array); copy them to write. An unaligned frame (never
  seen in practice) is copied so that consumers such as torch always get aligned memory. The
  coordinator relays maps by passing a MAPS message's decoded arrays straight to :func:`teach`:
  the same bytes go out without a copy.
- The config travels in its own frame, not in the header: it can exceed 4 KiB. Its sha256 is in
  the header and checked on decode; :func:`config_hash` is the sha256 of the utf-8 text, which
  the caller must produce canonically (the same dump on every host).
- HELLO's ``config_hash`` may be nil: a worker started without a config (``coteach worker
  --connect``) accepts the coordinator's from WELCOME. A non-nil hash must match.
- Security: HELLO's ``rank`` is only a request. With CURVE the coordinator derives the rank from
  the authenticated key and ignores this field; without CURVE it is a hint for the launcher.
  Paths in CKPT/RESTORE are checked here only for form (non-empty, bounded, no control
  characters); the peer must check that they lie inside its run directory.
- Staleness is the caller's job (only the coordinator knows the current incarnation);
  :func:`is_current` is the one-line check.
"""
from __future__ import annotations

import hashlib
import math
import re
import unicodedata
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Iterable, Mapping, Sequence

import msgpack
import numpy as np

from coteach.runtime.schedule import StepPlan
from coteach.runtime.task import ArraySpec

# --------------------------------------------------------------------------------------------------
# Constants and limits

PROTOCOL_VERSION = 2  # 2: LEAVE

MAX_HEADER_BYTES = 4096
MAX_ARRAYS = 64                      # arrays in one message
MAX_ARRAY_BYTES = 256 * 1024 * 1024  # one array
MAX_MESSAGE_BYTES = 1024 * 1024 * 1024  # all arrays of one message together
MAX_NDIM = 6
MAX_DIM = 2**31 - 1                  # one dim
MAX_ELEMENTS = MAX_ARRAY_BYTES       # elements of one array, zero dims counted as 1 (see _parse_table)
MAX_CONFIG_BYTES = 256 * 1024        # WELCOME's config frame
MAX_SCALARS = 64                     # entries in DONE's losses / timings
MAX_NAME_CHARS = 64                  # array names, loss names, task, run_id
MAX_REASON_BYTES = 1024              # REJECT / STOP reason
MAX_ERROR_BYTES = 2048               # ERROR message
MAX_PATH_BYTES = 1024
MAX_HELLO_BYTES = 1024               # a HELLO's one frame (what a stranger may make the coordinator read)
MAX_PEERS = 1024

_MAX_CONTAINER = 64                  # msgpack max_array_len / max_map_len

#: The dtypes allowed on the wire, by name, with their (little-endian) wire dtype.
DTYPES: dict[str, np.dtype] = {
    "uint8": np.dtype("|u1"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
    "float16": np.dtype("<f2"),
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
}

HELLO = "HELLO"
WELCOME = "WELCOME"
REJECT = "REJECT"
STEP = "STEP"
MAPS = "MAPS"
TEACH = "TEACH"
DONE = "DONE"
CKPT = "CKPT"
ACK = "ACK"
RESTORE = "RESTORE"
PING = "PING"
PONG = "PONG"
STOP = "STOP"
ERROR = "ERROR"
LEAVE = "LEAVE"

#: Kinds a coordinator accepts from peers, and kinds a peer accepts from the coordinator.
PEER_TO_COORD = frozenset({HELLO, MAPS, DONE, ACK, ERROR, LEAVE, PING, PONG})
COORD_TO_PEER = frozenset({WELCOME, REJECT, STEP, TEACH, CKPT, RESTORE, STOP, PING, PONG})

#: Kinds whose messages carry arrays (frames 1..n).
ARRAY_KINDS = frozenset({STEP, MAPS, TEACH})

#: Every ProtocolError code, with what it means.
ERROR_CODES = {
    "frames": "wrong number of frames, or a frame that is not a buffer",
    "header_size": "header frame larger than MAX_HEADER_BYTES",
    "header": "header is not a msgpack map with str keys (or uses bin/ext, or a malformed array table)",
    "type": "missing or unknown message type",
    "unexpected": "a known type that is not allowed here",
    "version": "HELLO from another protocol version",
    "keys": "missing or extra header keys",
    "field": "a field of the wrong type, out of range or not finite",
    "arrays": "arrays given to a kind that carries none, or too many arrays",
    "names": "bad, duplicate or unexpected array names",
    "dtype": "dtype not allowed, or not the expected one",
    "shape": "bad ndim or dims, too large, or not the expected shape",
    "nbytes": "a frame's byte count differs from prod(shape) * itemsize",
    "config": "WELCOME's config is too large, not utf-8, or does not match its hash",
}


class ProtocolError(ValueError):
    """A message that breaks the protocol. ``code`` is a short stable token (see ERROR_CODES)."""

    def __init__(self, reason: str, code: str):
        super().__init__(f"{code}: {reason}")
        self.reason = reason
        self.code = code
        self.sender: bytes | None = None  # set by recv_routed


def _package_version() -> str:
    try:
        return metadata.version("coteach")
    except metadata.PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


PACKAGE_VERSION = _package_version()


def _short(value: Any, limit: int = 60) -> str:
    """A bounded repr for error messages: never echo much of an attacker's bytes."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------------------------------
# Field validators: each checks a received value exactly, and coerces a value about to be sent
# (numpy scalars to Python types) before checking it the same way.


class _Field:
    def check(self, name: str, value: Any) -> Any:
        raise NotImplementedError

    def coerce(self, value: Any) -> Any:
        return value


def _bad(name: str, what: str, value: Any) -> ProtocolError:
    return ProtocolError(f"field {name!r}: expected {what}, got {_short(value)}", "field")


@dataclass(frozen=True)
class _Int(_Field):
    lo: int
    hi: int
    nullable: bool = False

    def check(self, name: str, value: Any) -> Any:
        if value is None and self.nullable:
            return None
        if type(value) is not int or not self.lo <= value <= self.hi:
            nil = " or nil" if self.nullable else ""
            raise _bad(name, f"an int in [{self.lo}, {self.hi}]{nil}", value)
        return value

    def coerce(self, value: Any) -> Any:
        if isinstance(value, np.integer):
            return int(value)
        return value


@dataclass(frozen=True)
class _Float(_Field):
    lo: float = -math.inf
    hi: float = math.inf

    def check(self, name: str, value: Any) -> Any:
        if type(value) is not float or not math.isfinite(value) or not self.lo <= value <= self.hi:
            raise _bad(name, f"a finite float in [{self.lo}, {self.hi}]", value)
        return value

    def coerce(self, value: Any) -> Any:
        return _to_float(value)


def _to_float(value: Any) -> Any:
    if isinstance(value, (int, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
        return float(value)
    return value


@dataclass(frozen=True)
class _Bool(_Field):
    def check(self, name: str, value: Any) -> Any:
        if type(value) is not bool:
            raise _bad(name, "true or false", value)
        return value

    def coerce(self, value: Any) -> Any:
        return bool(value) if isinstance(value, np.bool_) else value


@dataclass(frozen=True)
class _Str(_Field):
    """A str of at most ``max_bytes`` utf-8 bytes, optionally matching ``pattern`` (full match)."""

    max_bytes: int
    pattern: re.Pattern[str] | None = None
    what: str = "a string"
    nullable: bool = False

    def check(self, name: str, value: Any) -> Any:
        if value is None and self.nullable:
            return None
        if type(value) is not str:
            raise _bad(name, self.what, value)
        try:
            size = len(value.encode("utf-8"))
        except UnicodeEncodeError:  # lone surrogates: only possible on the sending side
            raise _bad(name, f"{self.what} (valid unicode)", value) from None
        if size > self.max_bytes:
            raise _bad(name, f"{self.what} of at most {self.max_bytes} bytes", value)
        if self.pattern is not None and self.pattern.fullmatch(value) is None:
            raise _bad(name, self.what, value)
        return value


@dataclass(frozen=True)
class _Scalars(_Field):
    """A map of names to floats (DONE's losses and timings)."""

    finite: bool
    lo: float = -math.inf

    def check(self, name: str, value: Any) -> Any:
        if type(value) is not dict:
            raise _bad(name, "a map of names to floats", value)
        if len(value) > MAX_SCALARS:
            raise _bad(name, f"at most {MAX_SCALARS} entries", f"{len(value)} entries")
        for key, val in value.items():
            if type(key) is not str or _NAME.fullmatch(key) is None:
                raise _bad(name, "names matching " + _NAME.pattern, key)
            if type(val) is not float:
                raise _bad(f"{name}.{key}", "a float", val)
            if self.finite and (not math.isfinite(val) or val < self.lo):
                raise _bad(f"{name}.{key}", f"a finite float >= {self.lo}", val)
        return value

    def coerce(self, value: Any) -> Any:
        if isinstance(value, Mapping):
            return {k: _to_float(v) for k, v in value.items()}
        return value


_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_./-]{0,63}")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_PRINTABLE = re.compile(r"[\x20-\x7e]+")
_NO_CONTROL = re.compile(r"[^\x00-\x1f\x7f]+")

_INCARNATION = _Int(0, 2**31 - 1)
_STEP = _Int(0, 2**62)
_SHA = _Str(64, _SHA256, "a sha256 hex string")
_PATH = _Str(MAX_PATH_BYTES, _NO_CONTROL, "a non-empty path without control characters")
_REASON = _Str(MAX_REASON_BYTES, what="a string")
_RUN_ID = _Str(MAX_NAME_CHARS, _NAME, "a run id matching " + _NAME.pattern)

#: The exact header fields of every kind (besides "type", and "arrays" for ARRAY_KINDS).
SCHEMAS: dict[str, dict[str, _Field]] = {
    HELLO: {
        "protocol": _Int(0, 2**31 - 1),
        "package": _Str(64, _PRINTABLE, "a printable version string"),
        "task": _Str(MAX_NAME_CHARS, _NAME, "a task name matching " + _NAME.pattern),
        "config_hash": _Str(64, _SHA256, "a sha256 hex string", nullable=True),
        "rank": _Int(0, MAX_PEERS - 1, nullable=True),
        "pid": _Int(0, 2**32 - 1),
        "host": _Str(255, _PRINTABLE, "a printable host name"),
        "device": _Str(64, _PRINTABLE, "a printable device name"),
    },
    WELCOME: {
        "rank": _Int(0, MAX_PEERS - 1),
        "run_id": _RUN_ID,
        "incarnation": _INCARNATION,
        "config_hash": _SHA,
    },
    REJECT: {"reason": _REASON, "retryable": _Bool()},
    STEP: {
        "run_id": _RUN_ID,
        "incarnation": _INCARNATION,
        "step": _STEP,
        "epoch": _Int(0, 2**31 - 1),
        "R": _Float(0.0, 1.0),
        "lambda2": _Float(0.0),
        "lr": _Float(0.0),
    },
    MAPS: {"incarnation": _INCARNATION, "step": _STEP},
    TEACH: {"incarnation": _INCARNATION, "step": _STEP},
    DONE: {
        "incarnation": _INCARNATION,
        "step": _STEP,
        "losses": _Scalars(finite=False),
        "timings": _Scalars(finite=True, lo=0.0),
    },
    CKPT: {"incarnation": _INCARNATION, "step": _STEP, "path": _PATH},
    ACK: {"incarnation": _INCARNATION, "step": _STEP, "sha256": _SHA, "path": _PATH},
    RESTORE: {"incarnation": _INCARNATION, "step": _STEP, "path": _PATH, "sha256": _SHA},
    PING: {"seq": _Int(0, 2**63 - 1)},
    PONG: {"seq": _Int(0, 2**63 - 1)},
    STOP: {"reason": _REASON},
    ERROR: {
        "incarnation": _INCARNATION,
        "step": _Int(-1, 2**62),
        "message": _Str(MAX_ERROR_BYTES, what="a string"),
    },
    LEAVE: {"incarnation": _INCARNATION, "step": _Int(-1, 2**62), "signal": _Int(1, 64)},
}

KINDS = frozenset(SCHEMAS)


# --------------------------------------------------------------------------------------------------
# Messages


@dataclass
class Message:
    """A decoded message. ``arrays`` are read-only views of the received frames."""

    kind: str
    fields: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def config_hash(text: str) -> str:
    """sha256 hex of the (canonical) config YAML text, as utf-8."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _array_buffer(name: str, array: Any) -> tuple[list[Any], memoryview]:
    """The header entry and a zero-copy flat byte view of one array to send."""
    if type(name) is not str or _NAME.fullmatch(name) is None:
        raise ProtocolError(f"array name {_short(name)} does not match {_NAME.pattern}", "names")
    arr = np.asarray(array)
    dtype_name = arr.dtype.name if arr.dtype.kind in "uif" else str(arr.dtype)
    if dtype_name not in DTYPES:
        raise ProtocolError(f"array {name!r}: dtype {dtype_name} not in {sorted(DTYPES)}", "dtype")
    if arr.ndim > MAX_NDIM:
        raise ProtocolError(f"array {name!r}: {arr.ndim} dims > {MAX_NDIM}", "shape")
    if arr.nbytes > MAX_ARRAY_BYTES:
        raise ProtocolError(f"array {name!r}: {arr.nbytes} bytes > {MAX_ARRAY_BYTES}", "shape")
    wire = DTYPES[dtype_name]
    if arr.dtype != wire or not arr.flags.c_contiguous:
        arr = np.array(arr, dtype=wire, order="C")  # the only copy encode ever makes
    return [name, dtype_name, list(arr.shape)], arr.reshape(-1).view(np.uint8).data


def encode(
    kind: str, fields: Mapping[str, Any], arrays: Mapping[str, Any] | None = None
) -> list[bytes | memoryview]:
    """The frames of one message; send with ``sock.send_multipart(frames, copy=False)``.

    Raises :class:`ProtocolError` for anything :func:`decode` would reject.
    """
    if kind not in SCHEMAS:
        raise ProtocolError(f"unknown message type {_short(kind)}", "type")
    schema = SCHEMAS[kind]
    given = dict(fields)
    config_frame: bytes | None = None
    if kind == WELCOME:
        config = given.pop("config", None)
        if type(config) is not str:
            raise ProtocolError(f"WELCOME needs the config text as a str, got {_short(config)}", "config")
        config_frame = config.encode("utf-8")
        if len(config_frame) > MAX_CONFIG_BYTES:
            raise ProtocolError(f"config is {len(config_frame)} bytes > {MAX_CONFIG_BYTES}", "config")
        if given.get("config_hash") != hashlib.sha256(config_frame).hexdigest():
            raise ProtocolError("config_hash is not the sha256 of the config text", "config")
    _check_keys(kind, set(given), schema)
    header: dict[str, Any] = {"type": kind}
    for name, validator in schema.items():
        header[name] = validator.check(name, validator.coerce(given[name]))
    frames: list[bytes | memoryview] = []
    if kind in ARRAY_KINDS:
        arrays = {} if arrays is None else arrays
        if len(arrays) > MAX_ARRAYS:
            raise ProtocolError(f"{len(arrays)} arrays > {MAX_ARRAYS}", "arrays")
        table = []
        total = 0
        for name, array in arrays.items():
            entry, buf = _array_buffer(name, array)
            table.append(entry)
            frames.append(buf)
            total += buf.nbytes
        if total > MAX_MESSAGE_BYTES:
            raise ProtocolError(f"{total} array bytes > {MAX_MESSAGE_BYTES}", "shape")
        header["arrays"] = table
    elif arrays:
        raise ProtocolError(f"{kind} carries no arrays", "arrays")
    packed = _pack(header)
    if len(packed) > MAX_HEADER_BYTES:
        raise ProtocolError(f"header is {len(packed)} bytes > {MAX_HEADER_BYTES}", "header_size")
    if config_frame is not None:
        frames.append(config_frame)
    return [packed, *frames]


def _pack(header: Mapping[str, Any]) -> bytes:
    return msgpack.packb(header, use_bin_type=True)


def _unpack(raw: bytes) -> Any:
    return msgpack.unpackb(
        raw,
        raw=False,
        strict_map_key=True,
        max_str_len=MAX_HEADER_BYTES,
        max_bin_len=0,
        max_ext_len=0,
        max_array_len=_MAX_CONTAINER,
        max_map_len=_MAX_CONTAINER,
    )


def _check_keys(kind: str, keys: set[str], schema: Mapping[str, _Field]) -> None:
    missing = sorted(set(schema) - keys)
    extra = sorted(keys - set(schema))
    if missing or extra:
        raise ProtocolError(
            f"{kind}: missing keys {_short(missing)}, extra keys {_short(extra)}", "keys"
        )


def _as_buffer(frame: Any) -> memoryview:
    """A flat byte view of a received frame: bytes, bytearray, memoryview or zmq.Frame."""
    try:
        buf = frame.buffer if hasattr(frame, "buffer") else memoryview(frame)
        if buf.ndim != 1 or buf.format not in ("B", "b", "c"):
            buf = buf.cast("B")
        return buf
    except Exception as exc:  # not a buffer, or not a contiguous one
        raise ProtocolError(f"frame of type {type(frame).__name__} is not a buffer", "frames") from exc


def _parse_table(kind: str, table: Any) -> list[tuple[str, np.dtype, tuple[int, ...], int]]:
    """Validate the header's array table; returns (name, wire dtype, shape, nbytes) entries."""
    if type(table) is not list:
        raise ProtocolError(f"{kind}: 'arrays' must be a list, got {_short(table)}", "header")
    if len(table) > MAX_ARRAYS:
        raise ProtocolError(f"{len(table)} arrays > {MAX_ARRAYS}", "arrays")
    entries = []
    seen: set[str] = set()
    total = 0
    for entry in table:
        if type(entry) is not list or len(entry) != 3:
            raise ProtocolError(f"array entry {_short(entry)} is not [name, dtype, shape]", "header")
        name, dtype_name, shape = entry
        if type(name) is not str or _NAME.fullmatch(name) is None:
            raise ProtocolError(f"array name {_short(name)} does not match {_NAME.pattern}", "names")
        if name in seen:
            raise ProtocolError(f"duplicate array name {name!r}", "names")
        seen.add(name)
        if type(dtype_name) is not str or dtype_name not in DTYPES:
            raise ProtocolError(
                f"array {name!r}: dtype {_short(dtype_name)} not in {sorted(DTYPES)}", "dtype"
            )
        if type(shape) is not list or len(shape) > MAX_NDIM:
            raise ProtocolError(
                f"array {name!r}: shape {_short(shape)} is not a list of <= {MAX_NDIM} dims", "shape"
            )
        if any(type(d) is not int or not 0 <= d <= MAX_DIM for d in shape):
            raise ProtocolError(f"array {name!r}: shape {_short(shape)} has a bad dim", "shape")
        # Cap the element count as if every zero dim were 1: an empty array of shape [0, 2**40] passes
        # the byte count but numpy cannot make it (its dims multiply beyond intp).
        if math.prod(max(d, 1) for d in shape) > MAX_ELEMENTS:
            raise ProtocolError(f"array {name!r}: shape {_short(shape)} has too many elements", "shape")
        wire = DTYPES[dtype_name]
        nbytes = math.prod(shape) * wire.itemsize  # Python ints: no overflow
        if nbytes > MAX_ARRAY_BYTES:
            raise ProtocolError(f"array {name!r}: {nbytes} bytes > {MAX_ARRAY_BYTES}", "shape")
        total += nbytes
        if total > MAX_MESSAGE_BYTES:
            raise ProtocolError(f"array bytes > {MAX_MESSAGE_BYTES}", "shape")
        entries.append((name, wire, tuple(shape), nbytes))
    return entries


def _check_expected(
    entries: Sequence[tuple[str, np.dtype, tuple[int, ...], int]], expected: Mapping[str, ArraySpec]
) -> None:
    names = [e[0] for e in entries]
    if set(names) != set(expected):
        missing = sorted(set(expected) - set(names))
        extra = sorted(set(names) - set(expected))
        raise ProtocolError(f"missing arrays {_short(missing)}, unexpected {_short(extra)}", "names")
    for name, wire, shape, _ in entries:
        spec = expected[name]
        if wire != np.dtype(spec.dtype):
            raise ProtocolError(f"array {name!r}: dtype {wire.name}, expected {spec.dtype}", "dtype")
        if shape != tuple(spec.shape):
            raise ProtocolError(
                f"array {name!r}: shape {list(shape)}, expected {list(spec.shape)}", "shape"
            )


def decode(
    frames: Sequence[Any],
    expected_arrays: Mapping[str, ArraySpec] | None = None,
    allowed_kinds: Iterable[str] | None = None,
) -> Message:
    """Validate and decode one message (without the ROUTER's routing-id frame).

    ``expected_arrays`` (exact names, dtypes and shapes) applies to the array-bearing kinds;
    ``allowed_kinds`` restricts the kinds accepted here (e.g. :data:`PEER_TO_COORD`).
    Raises :class:`ProtocolError` and nothing else, whatever the input.
    """
    try:
        return _decode(frames, expected_arrays, allowed_kinds)
    except ProtocolError:
        raise
    except Exception as exc:  # noqa: BLE001 - a bug here must not become a crash of the receiver
        raise ProtocolError(f"undecodable message ({type(exc).__name__})", "header") from None


def _decode(
    frames: Sequence[Any],
    expected_arrays: Mapping[str, ArraySpec] | None,
    allowed_kinds: Iterable[str] | None,
) -> Message:
    if not isinstance(frames, (list, tuple)) or not 1 <= len(frames) <= 1 + MAX_ARRAYS:
        count = len(frames) if isinstance(frames, (list, tuple)) else type(frames).__name__
        raise ProtocolError(f"{count} frames, expected 1 to {1 + MAX_ARRAYS}", "frames")
    buffers = [_as_buffer(f) for f in frames]
    if buffers[0].nbytes > MAX_HEADER_BYTES:
        raise ProtocolError(f"header is {buffers[0].nbytes} bytes > {MAX_HEADER_BYTES}", "header_size")
    try:
        header = _unpack(bytes(buffers[0]))
    except Exception as exc:  # msgpack raises ValueError, StackError, UnicodeDecodeError, ...
        raise ProtocolError(f"header is not valid msgpack: {type(exc).__name__}", "header") from None
    if type(header) is not dict or any(type(k) is not str for k in header):
        raise ProtocolError(f"header is not a map with str keys: {_short(header)}", "header")

    kind = header.pop("type", None)
    if type(kind) is not str or kind not in SCHEMAS:
        raise ProtocolError(f"unknown message type {_short(kind)}", "type")
    if allowed_kinds is not None and kind not in allowed_kinds:
        raise ProtocolError(f"{kind} is not expected here", "unexpected")
    if kind == HELLO:
        version = header.get("protocol")
        if type(version) is int and version != PROTOCOL_VERSION:
            raise ProtocolError(
                f"peer speaks protocol {version}, this coordinator speaks {PROTOCOL_VERSION}", "version"
            )
    schema = SCHEMAS[kind]
    table = header.pop("arrays", None) if kind in ARRAY_KINDS else None
    if kind in ARRAY_KINDS and table is None:
        raise ProtocolError(f"{kind}: missing key 'arrays'", "keys")
    _check_keys(kind, set(header), schema)
    fields = {name: validator.check(name, header[name]) for name, validator in schema.items()}

    if kind in ARRAY_KINDS:
        entries = _parse_table(kind, table)
        if len(buffers) != 1 + len(entries):
            raise ProtocolError(
                f"{kind}: {len(buffers)} frames, header declares {len(entries)} arrays", "frames"
            )
        if expected_arrays is not None:
            _check_expected(entries, expected_arrays)
        arrays = {}
        for (name, wire, shape, nbytes), buf in zip(entries, buffers[1:]):
            if buf.nbytes != nbytes:
                raise ProtocolError(
                    f"array {name!r}: {buf.nbytes} bytes, {wire.name}{list(shape)} needs {nbytes}",
                    "nbytes",
                )
            try:  # cannot fail after the checks above; never let numpy's error escape as another type
                arr = np.frombuffer(buf, dtype=wire, count=math.prod(shape)).reshape(shape)
                if not arr.flags.aligned:
                    arr = arr.copy()
                arr.flags.writeable = False
            except (ValueError, TypeError, MemoryError) as exc:
                raise ProtocolError(f"array {name!r}: {type(exc).__name__}", "shape") from None
            arrays[name] = arr
        return Message(kind, fields, arrays)

    expected_frames = 2 if kind == WELCOME else 1
    if len(buffers) != expected_frames:
        raise ProtocolError(f"{kind}: {len(buffers)} frames, expected {expected_frames}", "frames")
    if kind == WELCOME:
        fields["config"] = _decode_config(buffers[1], fields["config_hash"])
    return Message(kind, fields)


def decode_stranger(frames: Sequence[Any]) -> Message:
    """What the coordinator reads from a sender that is not a member: a HELLO and nothing else.

    One frame of at most :data:`MAX_HELLO_BYTES`, checked before msgpack sees it; no array table is
    ever parsed for a stranger. Raises :class:`ProtocolError` (``frames``, ``header_size``, ``unexpected``,
    ...) for anything else.
    """
    if not isinstance(frames, (list, tuple)) or len(frames) != 1:
        count = len(frames) if isinstance(frames, (list, tuple)) else type(frames).__name__
        raise ProtocolError(f"{count} frames from a stranger, a HELLO has 1", "frames")
    size = _as_buffer(frames[0]).nbytes
    if size > MAX_HELLO_BYTES:
        raise ProtocolError(f"{size} bytes from a stranger > {MAX_HELLO_BYTES} (a HELLO)", "header_size")
    return decode(frames, allowed_kinds=(HELLO,))


#: The unicode categories :func:`printable` escapes: controls (C0, C1: terminal escapes, carriage returns),
#: format characters (bidi overrides and isolates U+202A-U+202E, U+2066-U+2069, marks, zero widths, BOM),
#: surrogates (unprintable: a lone one makes ``print`` raise), line and paragraph separators (U+2028, U+2029).
_UNPRINTABLE = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})


def _escape(ch: str) -> str:
    code = ord(ch)
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}" if code < 0x10000 else f"\\U{code:08x}"


def printable(text: str, limit: int = MAX_ERROR_BYTES) -> str:
    """Text from elsewhere (the wire, a file name) made safe to print on a terminal or in a log: every
    character of :data:`_UNPRINTABLE`'s categories shown as ``\\xNN`` / ``\\uNNNN``, newlines and tabs as
    spaces, at most ``limit`` characters. The one rule of the project: the console, the monitor and the
    launcher's commands use it too."""
    text = str(text).replace("\n", " ").replace("\t", " ")
    if not text.isprintable():  # the common case (plain text) costs one C-level scan
        text = "".join(_escape(c) if unicodedata.category(c) in _UNPRINTABLE else c for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _decode_config(buf: memoryview, expected_hash: str) -> str:
    if buf.nbytes > MAX_CONFIG_BYTES:
        raise ProtocolError(f"config is {buf.nbytes} bytes > {MAX_CONFIG_BYTES}", "config")
    raw = bytes(buf)
    if hashlib.sha256(raw).hexdigest() != expected_hash:
        raise ProtocolError("config does not match its config_hash", "config")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError("config is not utf-8", "config") from None


# --------------------------------------------------------------------------------------------------
# Typed builders, one per kind


def hello(
    task: str,
    config_hash: str | None,
    *,
    pid: int,
    host: str,
    device: str = "cpu",
    rank: int | None = None,
    package: str = PACKAGE_VERSION,
    protocol: int = PROTOCOL_VERSION,
) -> list[bytes | memoryview]:
    return encode(HELLO, dict(protocol=protocol, package=package, task=task,
                              config_hash=config_hash, rank=rank, pid=pid, host=host, device=device))


def welcome(rank: int, run_id: str, incarnation: int, config: str) -> list[bytes | memoryview]:
    return encode(WELCOME, dict(rank=rank, run_id=run_id, incarnation=incarnation,
                                config_hash=config_hash(config), config=config))


def reject(reason: str, retryable: bool) -> list[bytes | memoryview]:
    return encode(REJECT, dict(reason=_truncate(reason, MAX_REASON_BYTES), retryable=retryable))


def step(
    run_id: str,
    incarnation: int,
    plan: StepPlan,
    batch: Mapping[str, np.ndarray],
    theta: Mapping[str, np.ndarray],
) -> list[bytes | memoryview]:
    """STEP with the schedule values of ``plan``; arrays named ``batch/<k>`` and ``theta/<k>``."""
    arrays = {f"batch/{k}": v for k, v in batch.items()}
    arrays.update({f"theta/{k}": v for k, v in theta.items()})
    return encode(STEP, dict(run_id=run_id, incarnation=incarnation, step=plan.step,
                             epoch=plan.epoch, R=plan.R, lambda2=plan.lambda2, lr=plan.lr), arrays)


def step_spec(
    batch_spec: Mapping[str, ArraySpec], theta_spec: Mapping[str, ArraySpec]
) -> dict[str, ArraySpec]:
    """``expected_arrays`` for a STEP, from the task's batch and theta specs."""
    spec = {f"batch/{k}": v for k, v in batch_spec.items()}
    spec.update({f"theta/{k}": v for k, v in theta_spec.items()})
    return spec


def split_step(msg: Message) -> tuple[StepPlan, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A decoded STEP as (plan, batch, theta)."""
    f = msg.fields
    plan = StepPlan(step=f["step"], epoch=f["epoch"], R=f["R"], lambda2=f["lambda2"], lr=f["lr"])
    batch = {k[6:]: v for k, v in msg.arrays.items() if k.startswith("batch/")}
    theta = {k[6:]: v for k, v in msg.arrays.items() if k.startswith("theta/")}
    return plan, batch, theta


def maps(incarnation: int, step: int, arrays: Mapping[str, np.ndarray]) -> list[bytes | memoryview]:
    return encode(MAPS, dict(incarnation=incarnation, step=step), arrays)


def teach(incarnation: int, step: int, arrays: Mapping[str, np.ndarray]) -> list[bytes | memoryview]:
    """TEACH; pass a MAPS message's decoded arrays to relay the same bytes without a copy."""
    return encode(TEACH, dict(incarnation=incarnation, step=step), arrays)


def done(
    incarnation: int, step: int, losses: Mapping[str, float], timings: Mapping[str, float]
) -> list[bytes | memoryview]:
    return encode(DONE, dict(incarnation=incarnation, step=step, losses=losses, timings=timings))


def ckpt(incarnation: int, step: int, path: str) -> list[bytes | memoryview]:
    return encode(CKPT, dict(incarnation=incarnation, step=step, path=path))


def ack(incarnation: int, step: int, sha256: str, path: str) -> list[bytes | memoryview]:
    return encode(ACK, dict(incarnation=incarnation, step=step, sha256=sha256, path=path))


def restore(incarnation: int, step: int, path: str, sha256: str) -> list[bytes | memoryview]:
    return encode(RESTORE, dict(incarnation=incarnation, step=step, path=path, sha256=sha256))


def ping(seq: int) -> list[bytes | memoryview]:
    return encode(PING, dict(seq=seq))


def pong(seq: int) -> list[bytes | memoryview]:
    return encode(PONG, dict(seq=seq))


#: The reason of the STOP that ends a run which finished (or was interrupted and checkpointed).
STOP_FINISHED = "run finished"
#: How the reason of the STOP that precedes a restart after a fault begins (the fault follows in brackets);
#: a supervisor that restarts workers in place (docker/entrypoint.py) recognises it.
STOP_RESTART = "restart after a fault"
#: What a peer prints on stderr when a STOP ends it, followed by the STOP's reason in brackets.
STOPPED_LINE = "stopped by the coordinator"


def stop(reason: str) -> list[bytes | memoryview]:
    return encode(STOP, dict(reason=_truncate(reason, MAX_REASON_BYTES)))


def leave(incarnation: int, step: int, signum: int) -> list[bytes | memoryview]:
    """LEAVE: a member was sent ``signum`` (SIGTERM, SIGINT) and asks the run to stop after this step."""
    return encode(LEAVE, dict(incarnation=incarnation, step=step, signal=int(signum)))


def error(incarnation: int, step: int, message: str) -> list[bytes | memoryview]:
    """ERROR with a peer's exception text, truncated to MAX_ERROR_BYTES."""
    return encode(ERROR, dict(incarnation=incarnation, step=step,
                              message=_truncate(message, MAX_ERROR_BYTES)))


def _truncate(text: str, max_bytes: int) -> str:
    raw = text.encode("utf-8", "replace")  # lone surrogates become "?"
    if len(raw) > max_bytes:
        raw = raw[: max_bytes - 3] + b"..."
    return raw.decode("utf-8", "ignore")


# --------------------------------------------------------------------------------------------------
# Handshake and staleness


def check_hello(
    msg: Message, task: str, config_hash: str, package: str = PACKAGE_VERSION
) -> str | None:
    """None if a decoded HELLO may join; otherwise the reason for a non-retryable REJECT."""
    f = msg.fields
    if msg.kind != HELLO:
        return f"expected HELLO, got {msg.kind}"
    if f["protocol"] != PROTOCOL_VERSION:
        return f"protocol version {f['protocol']}, coordinator speaks {PROTOCOL_VERSION}"
    if f["package"] != package:
        return f"coteach version {f['package']!r}, coordinator runs {package!r}"
    if f["task"] != task:
        return f"task {f['task']!r}, this run trains {task!r}"
    if f["config_hash"] is not None and f["config_hash"] != config_hash:
        return f"config hash {f['config_hash'][:12]}..., this run's is {config_hash[:12]}..."
    return None


def is_current(msg: Message, incarnation: int, step: int | None = None) -> bool:
    """Whether ``msg`` belongs to ``incarnation`` (and ``step``, if given); else drop it as stale.

    Kinds without an incarnation (HELLO, PING, ...) are never stale when ``step`` is None, and
    never match a given step.
    """
    if "incarnation" not in msg.fields:
        return step is None
    if msg.fields["incarnation"] != incarnation:
        return False
    return step is None or msg.fields.get("step") == step


# --------------------------------------------------------------------------------------------------
# Socket helpers (the caller owns the socket, polling and timeouts)


def send(sock: Any, frames: Sequence[Any], routing_id: bytes | None = None) -> None:
    """Send encoded frames without copying them (prefix ``routing_id`` on a ROUTER)."""
    parts = list(frames) if routing_id is None else [routing_id, *frames]
    sock.send_multipart(parts, copy=False)


def recv(sock: Any, **kwargs: Any) -> Message:
    """Receive and decode one message on a DEALER (kwargs go to :func:`decode`)."""
    return decode(sock.recv_multipart(copy=False), **kwargs)


def recv_routed(sock: Any, **kwargs: Any) -> tuple[bytes, Message]:
    """Receive on a ROUTER: (routing id, message). A ProtocolError carries ``sender``."""
    parts = sock.recv_multipart(copy=False)
    sender = bytes(parts[0].buffer) if hasattr(parts[0], "buffer") else bytes(parts[0])
    try:
        return sender, decode(parts[1:], **kwargs)
    except ProtocolError as exc:
        exc.sender = sender
        raise
