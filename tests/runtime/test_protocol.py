"""The wire protocol: every kind round-trips, and every kind of bad input is rejected by code."""
from __future__ import annotations

import ast
import hashlib
import math
import pathlib
import random

import msgpack
import numpy as np
import pytest

from coteach.runtime import protocol as P
from coteach.runtime.protocol import ProtocolError
from coteach.runtime.schedule import StepPlan
from coteach.runtime.task import ArraySpec

SHA = "ab" * 32
SHA2 = "cd" * 32
CONFIG = "model:\n  name: amflow  # é\n" + "x: 1\n" * 2000  # > 4 KiB: needs its own frame


def pack(header, *frames):
    return [msgpack.packb(header, use_bin_type=True), *frames]


def rejects(code, frames, **kwargs):
    """decode(frames) raises ProtocolError with this code (and nothing else)."""
    assert code in P.ERROR_CODES
    with pytest.raises(ProtocolError) as info:
        P.decode(frames, **kwargs)
    assert info.value.code == code, info.value
    return info.value


def sample_arrays():
    rng = np.random.default_rng(0)
    return {
        "occ": rng.random((2, 1, 8, 16)).astype(np.float16),
        "mask": (rng.random((2, 1, 8, 16)) > 0.5).astype(np.uint8),
        "ids": np.arange(6, dtype=np.int64).reshape(2, 3),
        "scalar": np.array(3.5, dtype=np.float64),
        "empty": np.zeros((0, 4), dtype=np.int32),
        "f32": rng.random(5).astype(np.float32),
    }


def valid_step():
    batch = {"img1": np.arange(2 * 3 * 4 * 5, dtype=np.uint8).reshape(2, 3, 4, 5),
             "img2": np.ones((2, 3, 4, 5), np.uint8)}
    theta = {"flip": np.array([0.0, 1.0], np.float32), "seed": np.array([7, 9], np.int64)}
    plan = StepPlan(step=12, epoch=1, R=0.92, lambda2=0.0, lr=1e-4)
    return plan, batch, theta, P.step("run-1", 3, plan, batch, theta)


# --------------------------------------------------------------------------------------------------
# Round trips


CASES = {
    P.HELLO: (lambda: P.hello("flow", SHA, pid=123, host="node-1", device="cuda:0", rank=1),
              dict(protocol=P.PROTOCOL_VERSION, package=P.PACKAGE_VERSION, task="flow", config_hash=SHA, rank=1,
                   pid=123, host="node-1", device="cuda:0")),
    P.WELCOME: (lambda: P.welcome(1, "run-1", 2, CONFIG),
                dict(rank=1, run_id="run-1", incarnation=2, config_hash=P.config_hash(CONFIG),
                     config=CONFIG)),
    P.REJECT: (lambda: P.reject("config hash differs", False),
               dict(reason="config hash differs", retryable=False)),
    P.MAPS: (lambda: P.maps(2, 12, sample_arrays()), dict(incarnation=2, step=12)),
    P.TEACH: (lambda: P.teach(2, 12, sample_arrays()), dict(incarnation=2, step=12)),
    P.DONE: (lambda: P.done(2, 12, {"loss": 1.5, "loss_ph": float("nan")}, {"forward": 0.25}),
             dict(incarnation=2, step=12, losses={"loss": 1.5, "loss_ph": math.nan},
                  timings={"forward": 0.25})),
    P.CKPT: (lambda: P.ckpt(2, 12, "ckpt/peer-1.pt"), dict(incarnation=2, step=12, path="ckpt/peer-1.pt")),
    P.ACK: (lambda: P.ack(2, 12, SHA, "ckpt/peer-1.pt"),
            dict(incarnation=2, step=12, sha256=SHA, path="ckpt/peer-1.pt")),
    P.RESTORE: (lambda: P.restore(2, 12, "ckpt/peer-1.pt", SHA),
                dict(incarnation=2, step=12, path="ckpt/peer-1.pt", sha256=SHA)),
    P.PING: (lambda: P.ping(5), dict(seq=5)),
    P.PONG: (lambda: P.pong(5), dict(seq=5)),
    P.STOP: (lambda: P.stop("done"), dict(reason="done")),
    P.ERROR: (lambda: P.error(2, -1, "RuntimeError: boom"),
              dict(incarnation=2, step=-1, message="RuntimeError: boom")),
    P.LEAVE: (lambda: P.leave(2, -1, 15), dict(incarnation=2, step=-1, signal=15)),
}


def fields_equal(a, b):
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(fields_equal(a[k], b[k]) for k in a)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("kind", sorted(CASES))
def test_round_trip_every_kind(kind):
    build, fields = CASES[kind]
    msg = P.decode(build())
    assert msg.kind == kind
    assert fields_equal(msg.fields, fields), msg.fields
    if kind in P.ARRAY_KINDS:
        sent = sample_arrays()
        assert list(msg.arrays) == list(sent)
        for name, arr in sent.items():
            got = msg.arrays[name]
            assert got.dtype == arr.dtype and got.shape == arr.shape
            assert np.array_equal(got, arr)
            assert not got.flags.writeable
    else:
        assert msg.arrays == {}


def test_every_kind_has_a_round_trip_case():
    assert set(CASES) | {P.STEP} == P.KINDS


def test_step_round_trip_and_split():
    plan, batch, theta, frames = valid_step()
    assert len(frames) == 1 + 4
    spec = P.step_spec({k: ArraySpec(str(v.dtype), v.shape) for k, v in batch.items()},
                       {k: ArraySpec(str(v.dtype), v.shape) for k, v in theta.items()})
    msg = P.decode(frames, expected_arrays=spec, allowed_kinds=P.COORD_TO_PEER)
    assert msg.fields["run_id"] == "run-1" and msg.fields["incarnation"] == 3
    got_plan, got_batch, got_theta = P.split_step(msg)
    assert got_plan == plan
    assert got_batch.keys() == batch.keys() and got_theta.keys() == theta.keys()
    for k in batch:
        assert np.array_equal(got_batch[k], batch[k])
    for k in theta:
        assert np.array_equal(got_theta[k], theta[k]) and got_theta[k].dtype == theta[k].dtype


def test_encode_is_zero_copy_and_decode_views_the_frames():
    arr = np.arange(4 * 256, dtype=np.float16).reshape(4, 256)
    frames = P.maps(0, 0, {"occ": arr})
    assert isinstance(frames[1], memoryview)
    assert np.shares_memory(np.frombuffer(frames[1], np.uint8), arr)
    wire = [bytes(frames[0]), bytes(frames[1])]
    msg = P.decode(wire)
    assert np.shares_memory(msg.arrays["occ"], np.frombuffer(wire[1], np.uint8))
    # relaying the decoded arrays sends the received bytes again, still without a copy
    relayed = P.teach(0, 0, msg.arrays)
    assert np.shares_memory(np.frombuffer(relayed[1], np.uint8), np.frombuffer(wire[1], np.uint8))


def test_encode_converts_what_it_must():
    t = np.arange(12, dtype=np.float32).reshape(3, 4).T  # not C-contiguous
    big = np.arange(5, dtype=">i4")  # big-endian: sent little-endian
    msg = P.decode(P.maps(np.int64(1), np.int64(2), {"t": t, "big": big}))
    assert msg.fields == {"incarnation": 1, "step": 2}
    assert type(msg.fields["step"]) is int
    assert np.array_equal(msg.arrays["t"], t) and msg.arrays["t"].shape == (4, 3)
    assert np.array_equal(msg.arrays["big"], big) and msg.arrays["big"].dtype == np.dtype("<i4")
    plan = StepPlan(step=0, epoch=0, R=np.float32(1.0), lambda2=0, lr=np.float64(1e-3))
    fields = P.decode(P.step("r", 0, plan, {}, {})).fields
    assert type(fields["R"]) is float and type(fields["lambda2"]) is float


def test_socket_round_trip_is_zero_copy_over_inproc():
    zmq = pytest.importorskip("zmq")
    ctx = zmq.Context()
    router, dealer = ctx.socket(zmq.ROUTER), ctx.socket(zmq.DEALER)
    try:
        for s in (router, dealer):
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.RCVTIMEO, 5000)
        router.setsockopt(zmq.ROUTER_MANDATORY, 1)
        dealer.setsockopt(zmq.ROUTING_ID, b"peer-0")
        router.bind("inproc://protocol-test")
        dealer.connect("inproc://protocol-test")
        arr = np.random.default_rng(1).random((4, 1, 128, 128)).astype(np.float16)  # 128 KiB: above
        # pyzmq's copy threshold (64 KiB), below which copy=False still copies
        spec = {"occ": ArraySpec("float16", arr.shape)}
        P.send(dealer, P.maps(0, 7, {"occ": arr}))
        sender, msg = P.recv_routed(router, expected_arrays=spec, allowed_kinds=P.PEER_TO_COORD)
        assert sender == b"peer-0" and msg.kind == P.MAPS and msg.fields["step"] == 7
        got = msg.arrays["occ"]
        assert np.array_equal(got, arr)
        # inproc hands over the sender's buffer: nothing on the way copied it
        assert got.__array_interface__["data"][0] == arr.__array_interface__["data"][0]
        P.send(router, P.teach(0, 7, msg.arrays), routing_id=sender)
        back = P.recv(dealer, expected_arrays=spec, allowed_kinds=P.COORD_TO_PEER)
        assert back.kind == P.TEACH and np.array_equal(back.arrays["occ"], arr)
        assert back.arrays["occ"].__array_interface__["data"][0] == arr.__array_interface__["data"][0]
        # a bad message on a ROUTER says who sent it
        dealer.send_multipart([b"\xc1"])
        with pytest.raises(ProtocolError) as info:
            P.recv_routed(router)
        assert info.value.code == "header" and info.value.sender == b"peer-0"
    finally:
        router.close()
        dealer.close()
        ctx.term()


# --------------------------------------------------------------------------------------------------
# Frames and header


def test_wrong_frame_count():
    _, _, _, frames = valid_step()
    rejects("frames", [])
    rejects("frames", None)
    rejects("frames", b"not a list")
    rejects("frames", frames[:-1])  # too few
    rejects("frames", frames + [b"\x00"])  # too many
    rejects("frames", P.ping(1) + [b""])
    rejects("frames", P.welcome(0, "r", 0, "a: 1\n")[:1])
    rejects("frames", P.welcome(0, "r", 0, "a: 1\n") + [b""])
    rejects("frames", [b"\x80"] * (P.MAX_ARRAYS + 2))
    rejects("frames", [P.ping(1)[0], "a str is not a buffer"])
    rejects("frames", [P.ping(1)[0], 12])

    class Odd:
        buffer = 5  # looks like a zmq.Frame, is not one

    rejects("frames", [Odd()])


def test_oversized_header():
    header = msgpack.packb({"type": "STOP", "reason": "x" * P.MAX_HEADER_BYTES})
    assert len(header) > P.MAX_HEADER_BYTES
    rejects("header_size", [header])
    # encode refuses to build one: 64 arrays with long names and 6 dims
    arrays = {f"{'n' * 60}{i:02d}": np.zeros((1,) * 6, np.uint8) for i in range(P.MAX_ARRAYS)}
    with pytest.raises(ProtocolError) as info:
        P.maps(0, 0, arrays)
    assert info.value.code == "header_size"


@pytest.mark.parametrize("raw", [
    b"",
    b"\xc1",  # never used in msgpack
    b"\x92\x01",  # truncated array
    msgpack.packb({"type": "PING", "seq": 1}) + b"\x00",  # extra data
    msgpack.packb([1, 2, 3]),  # not a map
    msgpack.packb(7),
    msgpack.packb("PING"),
    msgpack.packb(None),
    msgpack.packb({1: "PING"}),  # non-str key
    msgpack.packb({"type": "PING", 2: 1}),
    msgpack.packb({b"type": "PING"}, use_bin_type=True),  # bin key
    msgpack.packb({"type": "STOP", "reason": b"bytes"}, use_bin_type=True),  # bin value
    msgpack.packb({"type": "STOP", "reason": msgpack.ExtType(1, b"xyz")}),  # ext
    msgpack.packb({"type": "STOP", "reason": msgpack.Timestamp(1, 0)}),  # ext -1
    b"\x91" * 3000 + b"\x00",  # deep nesting
    b"\xa2\xff\xfe",  # invalid utf-8 str
    msgpack.packb({"type": "DONE", "incarnation": 0, "step": 0, "timings": {},
                   "losses": {f"l{i}": 0.0 for i in range(P.MAX_SCALARS + 1)}}),  # map too long
])
def test_malformed_header(raw):
    rejects("header", [raw])


def test_random_bytes_header():
    rng = random.Random(1234)
    for _ in range(50):
        raw = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 200)))
        with pytest.raises(ProtocolError) as info:
            P.decode([raw])
        assert info.value.code in {"header", "type"}


def test_unknown_type_and_unexpected_kind():
    rejects("type", pack({"seq": 1}))
    rejects("type", pack({"type": "FOO", "seq": 1}))
    rejects("type", pack({"type": 3, "seq": 1}))
    rejects("type", pack({"type": "ping", "seq": 1}))
    rejects("unexpected", P.step("r", 0, StepPlan(0, 0, 1.0, 0.0, 0.1), {}, {}), allowed_kinds=P.PEER_TO_COORD)
    rejects("unexpected", P.hello("flow", SHA, pid=1, host="h"), allowed_kinds=P.COORD_TO_PEER)
    with pytest.raises(ProtocolError) as info:
        P.encode("FOO", {})
    assert info.value.code == "type"


def test_missing_and_extra_keys():
    rejects("keys", pack({"type": "PING"}))
    rejects("keys", pack({"type": "PING", "seq": 1, "extra": 2}))
    rejects("keys", pack({"type": "DONE", "incarnation": 0, "losses": {}, "timings": {}}))
    rejects("keys", pack({"type": "MAPS", "incarnation": 0, "step": 0}))  # no "arrays"
    rejects("keys", pack({"type": "PING", "seq": 1, "arrays": []}))  # arrays on a kind without
    with pytest.raises(ProtocolError) as info:
        P.encode(P.PING, {"seq": 1, "extra": 2})
    assert info.value.code == "keys"
    with pytest.raises(ProtocolError) as info:
        P.encode(P.PING, {"seq": 1}, {"a": np.zeros(1)})
    assert info.value.code == "arrays"


def step_header(**changes):
    header = {"type": "STEP", "run_id": "r", "incarnation": 0, "step": 0, "epoch": 0, "R": 1.0,
              "lambda2": 0.0, "lr": 1e-4, "arrays": []}
    header.update(changes)
    return pack(header)


@pytest.mark.parametrize("changes", [
    {"step": True},  # bool is not an int
    {"incarnation": False},
    {"step": -1},
    {"step": 2**63},
    {"step": 1.0},
    {"step": "1"},
    {"step": None},
    {"lr": "0.1"},  # str for float
    {"lr": 1},  # int for float: the encoder always sends floats
    {"lr": True},
    {"R": math.nan},
    {"R": math.inf},
    {"lr": -math.inf},
    {"lr": math.inf},
    {"R": 1.5},
    {"lambda2": -0.1},
    {"run_id": ""},
    {"run_id": "a b"},
    {"run_id": "x" * 65},
    {"run_id": 5},
])
def test_wrong_field_types(changes):
    rejects("field", step_header(**changes))


def test_wrong_field_values_in_other_kinds():
    ok = {"type": "DONE", "incarnation": 0, "step": 0, "losses": {"loss": 1.0}, "timings": {"t": 0.1}}
    assert P.decode(pack(ok)).fields["losses"] == {"loss": 1.0}
    rejects("field", pack({**ok, "losses": {"loss": 1}}))
    rejects("field", pack({**ok, "losses": {"loss": "1.0"}}))
    rejects("field", pack({**ok, "losses": {"bad name": 1.0}}))
    rejects("field", pack({**ok, "losses": [1.0]}))
    rejects("field", pack({**ok, "timings": {"t": math.nan}}))
    rejects("field", pack({**ok, "timings": {"t": -1.0}}))
    hello = msgpack.unpackb(P.hello("flow", SHA, pid=1, host="h")[0])
    rejects("field", pack({**hello, "config_hash": "AB" * 32}))
    rejects("field", pack({**hello, "config_hash": "ab" * 31}))
    rejects("field", pack({**hello, "rank": P.MAX_PEERS}))
    rejects("field", pack({**hello, "host": "bad\nhost"}))
    rejects("field", pack({**hello, "task": "../flow"}))
    rejects("field", pack({"type": "REJECT", "reason": "r", "retryable": 1}))
    rejects("field", pack({"type": "REJECT", "reason": "r" * (P.MAX_REASON_BYTES + 1), "retryable": True}))
    rejects("field", pack({"type": "CKPT", "incarnation": 0, "step": 0, "path": "a\x00b"}))
    rejects("field", pack({"type": "CKPT", "incarnation": 0, "step": 0, "path": ""}))
    rejects("field", pack({"type": "ACK", "incarnation": 0, "step": 0, "sha256": "x", "path": "p"}))
    rejects("field", pack({"type": "ERROR", "incarnation": 0, "step": -2, "message": "m"}))
    with pytest.raises(ProtocolError) as info:
        P.done(0, 0, {f"l{i}": 0.0 for i in range(P.MAX_SCALARS + 1)}, {})
    assert info.value.code == "field"
    with pytest.raises(ProtocolError) as info:
        P.ckpt(0, True, "p")
    assert info.value.code == "field"


def test_error_and_reason_are_truncated_to_fit():
    msg = P.decode(P.error(0, 3, "é" * 10_000))
    assert len(msg.fields["message"].encode()) <= P.MAX_ERROR_BYTES
    assert msg.fields["message"].endswith("...")
    assert len(P.decode(P.stop("s" * 5000)).fields["reason"]) <= P.MAX_REASON_BYTES


# --------------------------------------------------------------------------------------------------
# Arrays


def maps_raw(table, *frames):
    return pack({"type": "MAPS", "incarnation": 0, "step": 0, "arrays": table}, *frames)


@pytest.mark.parametrize("dtype", ["object", "complex64", "<U4", "bool", "float32 ", "float128", "", 4])
def test_wrong_dtype_in_header(dtype):
    rejects("dtype", maps_raw([["a", dtype, [1]]], b"\x00" * 16))


@pytest.mark.parametrize("array", [
    np.array([object()], dtype=object),
    np.zeros(2, np.complex64),
    np.array(["abcd"], dtype="<U4"),
    np.zeros(2, bool),
    np.zeros(2, np.uint16),
])
def test_encode_refuses_other_dtypes(array):
    with pytest.raises(ProtocolError) as info:
        P.maps(0, 0, {"a": array})
    assert info.value.code == "dtype"


def test_shape_and_byte_count():
    four = b"\x00" * 4
    assert P.decode(maps_raw([["a", "float32", [1]]], four)).arrays["a"].shape == (1,)
    rejects("nbytes", maps_raw([["a", "float32", [2]]], four))
    rejects("nbytes", maps_raw([["a", "float16", [1]]], four))
    rejects("nbytes", maps_raw([["a", "uint8", [0]]], four))
    rejects("shape", maps_raw([["a", "uint8", [-4]]], four))
    rejects("shape", maps_raw([["a", "uint8", [2, -2]]], four))
    rejects("shape", maps_raw([["a", "uint8", [1] * (P.MAX_NDIM + 1)]], b"\x00"))
    rejects("shape", maps_raw([["a", "uint8", [4.0]]], four))
    rejects("shape", maps_raw([["a", "uint8", [True] * 4]], b"\x00"))
    rejects("shape", maps_raw([["a", "uint8", 4]], four))
    rejects("shape", maps_raw([["a", "float64", [2**40, 2**40]]], four))  # no allocation tried
    rejects("shape", maps_raw([["a", "uint8", [P.MAX_ARRAY_BYTES + 1]]], four))
    rejects("shape", maps_raw([[f"a{i}", "uint8", [2**28]] for i in range(5)], *[four] * 5))
    rejects("header", maps_raw([["a", "uint8"]], four))
    rejects("header", maps_raw({"a": 1}, four))
    with pytest.raises(ProtocolError) as info:
        P.maps(0, 0, {"a": np.zeros((1,) * (P.MAX_NDIM + 1), np.uint8)})
    assert info.value.code == "shape"


def test_array_names():
    one = b"\x00"
    rejects("names", maps_raw([["a", "uint8", [1]], ["a", "uint8", [1]]], one, one))
    for bad in ["", "a b", "../etc", "/abs", "x" * 65, 7, None]:
        rejects("names", maps_raw([[bad, "uint8", [1]]], one))
    with pytest.raises(ProtocolError) as info:
        P.maps(0, 0, {"a b": np.zeros(1, np.uint8)})
    assert info.value.code == "names"


def test_expected_arrays():
    frames = P.maps(0, 0, {"occ": np.zeros((2, 1, 4, 4), np.float16)})
    good = {"occ": ArraySpec("float16", (2, 1, 4, 4))}
    assert P.decode(frames, expected_arrays=good).arrays["occ"].shape == (2, 1, 4, 4)
    rejects("names", frames, expected_arrays={"occ_b": good["occ"]})
    rejects("names", frames, expected_arrays={**good, "more": good["occ"]})
    rejects("names", frames, expected_arrays={})
    rejects("dtype", frames, expected_arrays={"occ": ArraySpec("float32", (2, 1, 4, 4))})
    rejects("shape", frames, expected_arrays={"occ": ArraySpec("float16", (2, 1, 4, 5))})
    rejects("shape", frames, expected_arrays={"occ": ArraySpec("float16", (2, 4, 4))})


# --------------------------------------------------------------------------------------------------
# Handshake, config, staleness


def test_hello_version_and_check_hello():
    other = P.PROTOCOL_VERSION + 1
    frames = P.hello("flow", SHA, pid=1, host="h", protocol=other)
    err = rejects("version", frames)
    assert str(other) in err.reason
    hello = msgpack.unpackb(frames[0])
    # another version is named even if its HELLO has other keys
    rejects("version", pack({"type": "HELLO", "protocol": 7, "whatever": 1}))

    def check(**kw):
        return P.check_hello(P.decode(P.hello(pid=1, host="h", **kw)), task="flow", config_hash=SHA)

    assert check(task="flow", config_hash=SHA) is None
    assert check(task="flow", config_hash=None) is None  # adopts the coordinator's config
    assert "task" in check(task="stereo", config_hash=SHA)
    assert "config" in check(task="flow", config_hash=SHA2)
    assert "version" in check(task="flow", config_hash=SHA, package="9.9.9")
    msg = P.Message(P.HELLO, {k: v for k, v in hello.items() if k != "type"})
    assert "protocol" in P.check_hello(msg, "flow", SHA)
    assert P.check_hello(P.decode(P.ping(0)), "flow", SHA) is not None


def test_welcome_config_frame():
    text = "a: 1\n"
    header = P.welcome(0, "r", 0, text)[0]
    assert P.decode([header, text.encode()]).fields["config"] == text
    rejects("config", [header, b"a: 2\n"])
    bad = b"\xff\xfe"
    rejects("config", [msgpack.packb({"type": "WELCOME", "rank": 0, "run_id": "r", "incarnation": 0,
                                      "config_hash": hashlib.sha256(bad).hexdigest()}), bad])
    big = "x" * (P.MAX_CONFIG_BYTES + 1)
    rejects("config", [msgpack.packb({"type": "WELCOME", "rank": 0, "run_id": "r", "incarnation": 0,
                                      "config_hash": P.config_hash(big)}), big.encode()])
    with pytest.raises(ProtocolError) as info:
        P.welcome(0, "r", 0, big)
    assert info.value.code == "config"
    with pytest.raises(ProtocolError) as info:
        P.encode(P.WELCOME, dict(rank=0, run_id="r", incarnation=0, config_hash=SHA, config=text))
    assert info.value.code == "config"


def test_config_hash():
    assert P.config_hash("a: 1\n") == hashlib.sha256(b"a: 1\n").hexdigest()
    assert P.config_hash("a: 1\n") != P.config_hash("a: 2\n")


def test_is_current():
    done = P.decode(P.done(3, 10, {"loss": 1.0}, {}))
    assert P.is_current(done, 3) and P.is_current(done, 3, 10)
    assert not P.is_current(done, 2) and not P.is_current(done, 3, 11)
    ping = P.decode(P.ping(1))
    assert P.is_current(ping, 3) and not P.is_current(ping, 3, 10)


# --------------------------------------------------------------------------------------------------
# Fuzz: nothing but ProtocolError, whatever arrives


def test_random_multipart_messages_raise_only_protocol_error():
    rng = random.Random(2024)
    valid = [CASES[k][0]() for k in sorted(CASES)] + [valid_step()[3]]
    valid = [[bytes(f) for f in frames] for frames in valid]
    codes = set()
    decoded = 0
    for i in range(400):
        if i % 2 == 0:  # random frames
            frames = [bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 300)))
                      for _ in range(rng.randrange(0, 6))]
        else:  # a valid message, mutated
            frames = [bytearray(f) for f in rng.choice(valid)]
            for _ in range(rng.randrange(1, 4)):
                f = rng.randrange(len(frames))
                op = rng.randrange(4)
                if op == 0 and frames[f]:
                    frames[f][rng.randrange(len(frames[f]))] = rng.getrandbits(8)
                elif op == 1:
                    del frames[f][rng.randrange(len(frames[f]) + 1):]
                elif op == 2:
                    frames.insert(f, bytearray(rng.randbytes(rng.randrange(0, 40))))
                elif len(frames) > 1:
                    del frames[f]
            frames = [bytes(f) for f in frames]
        try:
            P.decode(frames, expected_arrays=None)
            decoded += 1
        except ProtocolError as exc:
            assert exc.code in P.ERROR_CODES
            codes.add(exc.code)
    assert {"frames", "header", "nbytes"} <= codes, codes
    assert decoded < 200


# --------------------------------------------------------------------------------------------------
# What the module may not do


SOURCE = pathlib.Path(P.__file__).read_text()


def test_no_pickle_based_apis():
    for word in ["pickle", "recv_pyobj", "send_pyobj", "msgpack_numpy", "eval(", "exec(",
                 "allow_pickle", "__reduce__"]:
        assert word not in SOURCE, word


def test_imports_stay_task_agnostic_and_small():
    allowed = {"__future__", "hashlib", "math", "re", "unicodedata", "dataclasses", "importlib", "typing",
               "msgpack", "numpy", "coteach.runtime.schedule", "coteach.runtime.task"}
    imported = set()
    for node in ast.walk(ast.parse(SOURCE)):
        if isinstance(node, ast.Import):
            imported |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module)
    assert imported <= allowed, imported - allowed


@pytest.mark.parametrize("raw, shown", [
    ("a\x1b[2Jb", "a\\x1b[2Jb"),                                       # terminal escapes (C0)
    ("\r\x07\x9b\x85", "\\x0d\\x07\\x9b\\x85"),                            # carriage return, bell, C1
    ("x\u202ey\u2066z\u2069", "x\\u202ey\\u2066z\\u2069"),               # bidi override, isolates
    ("one\u2028two\u2029", "one\\u2028two\\u2029"),                     # line / paragraph separators
    ("zero\u200bwidth\u200f\ufeff\u061c", "zero\\u200bwidth\\u200f\\ufeff\\u061c"),  # other format characters
    ("tag\U000e0041", "tag\\U000e0041"),                                # beyond the BMP
    ("lone\udc80", "lone\\udc80"),                                      # a surrogate (print would raise)
    ("line\nnext\ttab", "line next tab"),
    ("é 中 😀 [bold]\u00a0x", "é 中 😀 [bold]\u00a0x"),                  # printable text stays as it is
])
def test_printable_escapes_control_format_and_bidi_characters(raw, shown):
    assert P.printable(raw) == shown
    assert P.printable(shown) == shown  # printing it again changes nothing
    assert P.printable("x" * 100 + raw, 10) == "xxxxxxx..."
