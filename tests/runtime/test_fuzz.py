"""Property-based fuzzing of the wire (Hypothesis): structured messages with one thing wrong, extreme
dims, wrong frame counts and phases, huge frame counts and random bytes. :func:`protocol.decode` only
ever returns a Message or raises ProtocolError, in bounded time and memory; a live coordinator fed the
same by a stranger finishes its run with the clean run's trace. Derandomized: the examples are the
same on every run, so it cannot flake; the counts keep it to seconds."""
from __future__ import annotations

import struct
import tempfile
import threading
import tracemalloc
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coteach.runtime import protocol
from coteach.runtime.events import EventKind
from coteach.runtime.metrics import read_metrics
from coteach.runtime.task import ArraySpec
from coteach.runtime.wire_guard import GuardLimits, GuardViolation, ZmtpReader
from tests.runtime.strangers import huge_dim_maps
from tests.runtime.zmtp_wire import GREETING, READY
from tests.runtime.test_distributed import Recorder, losses, run_distributed, run_local, toy_config

SHA = "a" * 64
TEMPLATES = {  # one valid header per kind (the HELLO's task is not the run's: never admitted)
    protocol.HELLO: dict(protocol=protocol.PROTOCOL_VERSION, package=protocol.PACKAGE_VERSION, task="other",
                         config_hash=None, rank=0, pid=1, host="h", device="cpu"),
    protocol.WELCOME: dict(rank=0, run_id="r", incarnation=0, config_hash=SHA),
    protocol.REJECT: dict(reason="no", retryable=False),
    protocol.STEP: dict(run_id="r", incarnation=0, step=0, epoch=0, R=1.0, lambda2=0.0, lr=0.01),
    protocol.MAPS: dict(incarnation=0, step=0),
    protocol.TEACH: dict(incarnation=0, step=0),
    protocol.DONE: dict(incarnation=0, step=0, losses={"loss": 1.0}, timings={"teach_s": 0.1}),
    protocol.CKPT: dict(incarnation=0, step=0, path="checkpoints/x.pt"),
    protocol.ACK: dict(incarnation=0, step=0, sha256=SHA, path="checkpoints/x.pt"),
    protocol.RESTORE: dict(incarnation=0, step=0, path="checkpoints/x.pt", sha256=SHA),
    protocol.PING: dict(seq=1),
    protocol.PONG: dict(seq=1),
    protocol.STOP: dict(reason="bye"),
    protocol.ERROR: dict(incarnation=0, step=-1, message="boom"),
    protocol.LEAVE: dict(incarnation=0, step=-1, signal=15),
}

# values msgpack can carry, biased to the edges
scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1),
    st.sampled_from([0, -1, 2**31, 2**62 + 1, 2**63 - 1, 2**64 - 1]),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=80), st.binary(max_size=80))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=6),
                                                        st.dictionaries(st.text(max_size=8), inner, max_size=6)),
                      max_leaves=20)
dims = st.one_of(st.integers(0, 8), st.sampled_from([0, 1, 2**31 - 1, 2**31, 2**32, 2**62, 2**63 - 1, 2**64 - 1]),
                 st.integers(-(2**63), 2**64 - 1))
array_entry = st.tuples(st.one_of(st.sampled_from(["suspicion", "batch/x", "theta/jitter", "a" * 65, "../x", ""]),
                                  st.text(max_size=10)),
                        st.one_of(st.sampled_from(sorted(protocol.DTYPES)), st.sampled_from(["object", "V8", "<U4"]),
                                  st.text(max_size=6)),
                        st.lists(dims, max_size=8)).map(list)


@st.composite
def headers(draw) -> dict:
    """A valid header of some kind with (at most) one field wrong, missing or extra."""
    kind = draw(st.sampled_from(sorted(TEMPLATES)))
    header = {"type": kind, **TEMPLATES[kind]}
    if kind in protocol.ARRAY_KINDS:
        header["arrays"] = draw(st.lists(array_entry, max_size=4))
    how = draw(st.sampled_from(["none", "change", "drop", "add", "type"]))
    key = draw(st.sampled_from(sorted(header)))
    if how == "change":
        header[key] = draw(values)
    elif how == "drop":
        header.pop(key)
    elif how == "add":
        header[draw(st.text(max_size=10))] = draw(values)
    elif how == "type":
        header["type"] = draw(st.one_of(st.sampled_from(sorted(protocol.KINDS)), values))
    return header


def _pack(header: dict) -> bytes:
    try:
        return msgpack.packb(header, use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return msgpack.packb({"type": header.get("type") if isinstance(header.get("type"), str) else "X"})


@st.composite
def messages(draw) -> list[bytes]:
    """The frames of one hostile message."""
    shape = draw(st.sampled_from(["structured", "structured", "structured", "random", "huge_count", "huge_dims"]))
    if shape == "random":
        return draw(st.lists(st.binary(max_size=300), max_size=5))
    if shape == "huge_dims":
        return huge_dim_maps()
    header = draw(headers())
    frames = [_pack(header)]
    table = header.get("arrays") if isinstance(header.get("arrays"), list) else []
    for entry in table[:4]:  # byte counts right, or off by a little
        try:
            n = int(np.prod([d for d in entry[2] if isinstance(d, int) and 0 <= d < 64] or [1]))
            size = n * protocol.DTYPES.get(entry[1], np.dtype("u1")).itemsize
        except (TypeError, IndexError, ValueError, AttributeError):
            size = 0
        frames.append(bytes(max(0, min(4096, size + draw(st.integers(-2, 2))))))
    if header.get("type") == protocol.WELCOME:
        frames.append(draw(st.binary(max_size=64)))
    if shape == "huge_count":
        frames += [b""] * draw(st.integers(60, 5000))
    else:
        extra = draw(st.integers(-1, 2))  # a frame too many or too few
        frames = frames[:-1] if extra < 0 and len(frames) > 1 else frames + [b"x"] * max(0, extra - 1)
    return frames


FAST = settings(max_examples=300, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _bounded(call) -> None:
    tracemalloc.start()
    try:
        try:
            msg = call()
        except protocol.ProtocolError as exc:
            assert exc.code in protocol.ERROR_CODES and len(str(exc)) < 400
        else:
            assert isinstance(msg, protocol.Message)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20, f"decoding used {peak} bytes"


@FAST
@given(messages(), st.sampled_from([None, protocol.PEER_TO_COORD, protocol.COORD_TO_PEER]), st.booleans())
def test_decode_returns_a_message_or_raises_protocol_error(frames, kinds, with_spec):
    spec = {"suspicion": ArraySpec("float16", (8,))} if with_spec else None
    _bounded(lambda: protocol.decode(frames, expected_arrays=spec, allowed_kinds=kinds))


@FAST
@given(messages())
def test_decode_stranger_returns_a_hello_or_raises_protocol_error(frames):
    _bounded(lambda: protocol.decode_stranger(frames))


# --------------------------------------------------------------------------------------------------
# The wire guard's reading of a ZMTP stream: multipart and subscription frames

_GUARD = GuardLimits(max_frame_bytes=4096, max_frames=4, max_message_bytes=8192, subscribe_topic=None)
_SUB_GUARD = GuardLimits(max_frame_bytes=256, max_frames=1, max_message_bytes=256, subscribe_topic=b"telemetry",
                         max_subscriptions=4)


@st.composite
def zmtp_frames(draw):
    """A run of ZMTP frames after a valid greeting and READY: any flags, sizes near the limits, data or
    commands (subscriptions among them), the body cut anywhere."""
    frames = []
    for _ in range(draw(st.integers(0, 12))):
        flags = draw(st.sampled_from([0x00, 0x01, 0x02, 0x03, 0x04, 0x06, 0x05, 0x08, 0xFF]))
        body = draw(st.one_of(st.binary(max_size=300),
                              st.sampled_from([b"\x01telemetry", b"\x00", b"\x01tele", b"\x01" + b"x" * 200,
                                               b"\x09SUBSCRIBE", b"\x09SUBSCRIBEtelemetry", b"\x06CANCEL",
                                               b"\x04PING\x00\x00", b"\x05READY", b"\x07MESSAGE" + bytes(40)])))
        size = draw(st.one_of(st.just(len(body)), st.integers(0, 2**64 - 1)))
        head = bytes([flags]) + (struct.pack(">Q", size) if flags & 0x02 else bytes([size & 0xFF]))
        frames.append(head + body)
    return b"".join(frames)[: draw(st.integers(0, 10_000))]


@FAST
@given(zmtp_frames(), st.booleans(), st.integers(1, 64))
def test_the_guard_reads_any_stream_with_a_verdict_and_bounded_state(stream, subscriptions, piece):
    """Whatever follows the handshake, fed in any pieces: no exception but GuardViolation, and the reader
    never holds more than one command's bytes (data is counted, never kept)."""
    reader = ZmtpReader(_SUB_GUARD if subscriptions else _GUARD)
    reader.feed(GREETING + READY)
    try:
        for i in range(0, len(stream), piece):
            reader.feed(stream[i:i + piece])
            assert len(reader._buf) <= 4096
    except GuardViolation as exc:
        assert exc.code in {"framing", "command_size", "order", "frame_size", "message_size", "subscription",
                            "subscriptions", "command", "greeting"}


@FAST
@given(st.lists(st.lists(st.binary(max_size=2000), min_size=1, max_size=4), max_size=8))
def test_messages_within_the_limits_always_pass(messages):
    """Multipart messages of at most max_frames frames and max_message_bytes bytes never trip the guard."""
    reader = ZmtpReader(_GUARD)
    reader.feed(GREETING + READY)
    for message in messages:
        for i, frame in enumerate(message):
            more = 0x01 if i < len(message) - 1 else 0x00
            head = bytes([more | 0x02]) + struct.pack(">Q", len(frame)) if len(frame) > 255 else bytes([more, len(frame)])
            reader.feed(head + frame)


def test_decode_survives_frames_that_are_not_buffers():
    for frames in ([object()], [1, 2], "x", None, [b"\x80", None], [memoryview(b"ab").cast("B", (1, 2))]):
        with pytest.raises(protocol.ProtocolError):
            protocol.decode(frames)


# --------------------------------------------------------------------------------------------------
# The same against a live coordinator


class _Fuzzer(Recorder):
    """When the coordinator listens, and again after step 5, a stranger sends ``batch`` (twice)."""

    def __init__(self, batch: list[list[bytes]]):
        super().__init__()
        self.batch = batch
        self.endpoint: str | None = None
        self.threads: list[threading.Thread] = []

    def _attack(self) -> None:
        ctx = zmq.Context()
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 1)
        sock.connect(self.endpoint)
        for frames in self.batch * 2:
            if not frames:  # zero frames: nothing to send on a socket
                continue
            try:
                sock.send_multipart(frames, flags=zmq.NOBLOCK)
            except zmq.Again:
                pass
        sock.close(0)
        ctx.term()

    def _go(self) -> None:
        t = threading.Thread(target=self._attack, daemon=True)
        t.start()
        self.threads.append(t)

    def on_event(self, event):
        super().on_event(event)
        endpoint = event.fields.get("endpoint", "")
        if event.kind is EventKind.COORDINATOR_STARTED and endpoint.startswith("tcp://") and self.endpoint is None:
            self.endpoint = endpoint
            self._go()

    def on_step(self, plan, records):
        super().on_step(plan, records)
        if plan.step == 5:
            self._go()


@pytest.fixture(scope="module")
def clean_losses(tmp_path_factory):
    """The clean trace, from the local runtime (the distributed one equals it bit for bit: test_distributed)."""
    return losses(run_local(toy_config(transport="tcp"), tmp_path_factory.mktemp("fuzz-clean") / "run", steps=12))


@settings(max_examples=2, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                 HealthCheck.function_scoped_fixture])
@pytest.mark.slow
@given(st.lists(messages(), min_size=20, max_size=40))
def test_a_live_coordinator_fed_hostile_messages_finishes_with_the_clean_trace(clean_losses, batch):
    with tempfile.TemporaryDirectory() as tmp:
        fuzzer = _Fuzzer(batch)
        result = run_distributed(toy_config(transport="tcp", sleep=0.01), Path(tmp) / "run", steps=12,
                                 observer=fuzzer)
        for t in fuzzer.threads:
            t.join(timeout=30)
        assert fuzzer.threads, "the stranger never ran"
        assert result.steps_done == 12
        assert losses(read_metrics(Path(tmp) / "run" / "metrics.jsonl")) == clean_losses
