"""The wire guard: a libzmq socket behind it works as before; what a stranger sends that a runtime socket
never does is cut before libzmq buffers it (issue 29's unfinished message and subscription flood)."""
from __future__ import annotations

import socket
import struct
import time

import pytest
import zmq

from coteach.runtime.sockets import private_ipc_dir
from coteach.runtime.wire_guard import GuardLimits, GuardViolation, WireGuard, ZmtpReader
from tests.runtime.strangers import zmtp_client
from tests.runtime.zmtp_wire import GREETING, PING, READY, zmtp_frame

LIMITS = GuardLimits(max_frame_bytes=64 * 1024, max_frames=4, max_message_bytes=128 * 1024, max_connections=8,
                     handshake_timeout_s=1.0)


def _until(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture
def guarded():
    """A ROUTER on a private ipc endpoint, the guard on a TCP port in front of it."""
    ctx = zmq.Context()
    folder = private_ipc_dir()
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    router.bind(f"ipc://{folder}/router")
    guard = WireGuard(("127.0.0.1", 0), str(folder / "router"), LIMITS)
    guard.start()
    yield router, guard, f"tcp://127.0.0.1:{guard.address[1]}", ctx
    guard.close()
    router.close(0)
    ctx.term()


def test_messages_pass_both_ways_unchanged(guarded):
    router, guard, endpoint, ctx = guarded
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.setsockopt(zmq.ROUTING_ID, b"peer-0")
    dealer.connect(endpoint)
    payload = [b"header", bytes(range(256)) * 200, b""]
    dealer.send_multipart(payload)
    assert router.poll(10_000)
    rid, *frames = router.recv_multipart()
    assert rid == b"peer-0" and frames == payload
    big = bytes(60_000)
    for _ in range(50):  # more than the guard's chunk: relayed in pieces, in order
        router.send_multipart([rid, b"x", big])
    for _ in range(50):
        assert dealer.poll(10_000) and dealer.recv_multipart() == [b"x", big]
    assert guard.counts["connections"] == 1 and sum(v for k, v in guard.counts.items() if k != "connections") == 0
    dealer.close(0)


def test_curve_passes_through(guarded):
    router, guard, endpoint, ctx = guarded
    server_public, server_secret = zmq.curve_keypair()
    client_public, client_secret = zmq.curve_keypair()
    folder = private_ipc_dir()
    server = ctx.socket(zmq.ROUTER)
    server.setsockopt(zmq.LINGER, 0)
    server.setsockopt(zmq.CURVE_SERVER, 1)
    server.setsockopt(zmq.CURVE_SECRETKEY, server_secret)
    server.bind(f"ipc://{folder}/curve")
    curve_guard = WireGuard(("127.0.0.1", 0), str(folder / "curve"), LIMITS)
    curve_guard.start()
    try:
        client = ctx.socket(zmq.DEALER)
        client.setsockopt(zmq.LINGER, 0)
        client.setsockopt(zmq.CURVE_SERVERKEY, server_public)
        client.setsockopt(zmq.CURVE_PUBLICKEY, client_public)
        client.setsockopt(zmq.CURVE_SECRETKEY, client_secret)
        client.connect(f"tcp://127.0.0.1:{curve_guard.address[1]}")
        largest = bytes(LIMITS.max_frame_bytes)  # a frame at the bound: its encrypted box is 33 bytes more
        client.send_multipart([b"a", largest])
        assert server.poll(10_000)
        rid, *frames = server.recv_multipart()
        assert frames == [b"a", largest]
        server.send_multipart([rid, b"back"])
        assert client.poll(10_000) and client.recv_multipart() == [b"back"]
        client.close(0)
    finally:
        curve_guard.close()
        server.close(0)


def _rss_mib(pid: int | None = None) -> float:
    with open(f"/proc/{pid or 'self'}/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS")) / 1024


def test_an_unfinished_message_is_cut_before_libzmq_buffers_it(guarded):
    """Frames with MORE and never a last one, each under MAXMSGSIZE: without the guard libzmq holds every
    one (+249 MiB for 248 MiB sent, issue 29); through it the connection ends at max_message_bytes."""
    router, guard, endpoint, ctx = guarded
    before = _rss_mib()
    sock = zmtp_client(endpoint, b"DEALER")
    frame = bytes([0x03]) + struct.pack(">Q", 60_000) + bytes(60_000)
    sent = 0
    with pytest.raises(OSError):
        for _ in range(5000):  # 300 MB if nothing cut it
            sock.sendall(frame * 16)
            sent += 16 * len(frame)
    sock.close()
    assert sent < 64 * 1024 * 1024
    assert _until(lambda: guard.counts["message_size"] == 1)
    assert _rss_mib() - before < 32
    assert not router.poll(200)  # nothing reached the application


@pytest.mark.parametrize("what, code", [
    (PING, "command"),  # a ZMTP heartbeat: no runtime socket sends one (the libzmq abort behind a full queue)
    (zmtp_frame(b"\x04PING" + bytes(5000), command=True), "command_size"),  # ... nor a big one
    (zmtp_frame(b"\x09SUBSCRIBE" + b"t", command=True), "subscription"),  # a ROUTER takes no subscription
    (bytes([0x02]) + struct.pack(">Q", 2**40), "frame_size"),  # a frame over MAXMSGSIZE
    (bytes([0x05, 1, 0]), "framing"),  # a command with MORE
    (zmtp_frame(b"\x04NOPE", command=True), "command"),
])
def test_what_a_runtime_socket_never_sends_is_cut(guarded, what, code):
    router, guard, endpoint, ctx = guarded
    sock = zmtp_client(endpoint, b"DEALER")
    sock.sendall(what)
    assert _until(lambda: guard.counts[code] == 1), dict(guard.counts)
    sock.close()


def test_a_greeting_that_is_not_zmtp_3_null_or_curve_is_cut():
    reader = ZmtpReader(LIMITS)
    with pytest.raises(GuardViolation, match="greeting"):
        reader.feed(b"GET / HTTP/1.1\r\n" + bytes(48))
    plain = GREETING[:12] + b"PLAIN".ljust(20, b"\0") + GREETING[32:]
    with pytest.raises(GuardViolation, match="mechanism"):
        ZmtpReader(LIMITS).feed(plain)
    with pytest.raises(GuardViolation, match="before the handshake"):
        ZmtpReader(LIMITS).feed(GREETING + zmtp_frame(b"hello"))
    ok = ZmtpReader(LIMITS)
    for byte in GREETING + READY + zmtp_frame(b"hello"):  # one byte at a time: the same verdicts
        ok.feed(bytes([byte]))
    assert ok.handshaken


def test_only_subscriptions_to_the_topic_and_a_few_of_them():
    limits = GuardLimits(max_frame_bytes=256, max_frames=1, max_message_bytes=256, subscribe_topic=b"telemetry",
                         max_subscriptions=3)
    reader = ZmtpReader(limits)
    reader.feed(GREETING + READY)
    for topic in (b"telemetry", b"", b"tele"):  # what a monitor subscribes to, or a prefix of it
        reader.feed(zmtp_frame(b"\x01" + topic))
    with pytest.raises(GuardViolation, match="more than 3 subscriptions"):
        reader.feed(zmtp_frame(b"\x00telemetry"))
    for bad in (zmtp_frame(b"\x01" + b"x" * 200), zmtp_frame(b"\x01other"), bytes([0x01, 1, 1]) + zmtp_frame(b"x"),
                zmtp_frame(b"\x09SUBSCRIBE" + b"x" * 20, command=True)):
        fresh = ZmtpReader(limits)
        fresh.feed(GREETING + READY)
        with pytest.raises(GuardViolation, match="subscription"):
            fresh.feed(bad)


def test_idle_connections_time_out_and_their_number_is_capped(guarded):
    router, guard, endpoint, ctx = guarded
    host, port = "127.0.0.1", guard.address[1]
    idle = [socket.create_connection((host, port)) for _ in range(LIMITS.max_connections + 4)]
    assert _until(lambda: guard.counts["connections_refused"] == 4)
    assert _until(lambda: guard.counts["handshake_timeout"] == LIMITS.max_connections, timeout=10)
    assert not guard.links
    for s in idle:
        s.close()
    dealer = ctx.socket(zmq.DEALER)  # a real peer still gets in
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(endpoint)
    dealer.send(b"after")
    assert router.poll(10_000) and router.recv_multipart()[1] == b"after"
    dealer.close(0)


def test_a_full_descriptor_table_is_waited_out_by_a_checkpoint(monkeypatch, tmp_path):
    import errno

    from coteach.runtime import checkpoint
    from coteach.runtime.checkpoint import CheckpointError, atomic_write

    real = checkpoint._atomic_write
    failures = [OSError(errno.EMFILE, "Too many open files")] * 3

    def flaky(path, data):
        if failures:
            raise failures.pop()
        real(path, data)

    monkeypatch.setattr(checkpoint, "_atomic_write", flaky)
    atomic_write(tmp_path / "latest.json", b"{}")  # three EMFILEs, then written
    assert (tmp_path / "latest.json").read_bytes() == b"{}"
    monkeypatch.setattr(checkpoint, "DESCRIPTOR_WAIT_S", 0.3)
    monkeypatch.setattr(checkpoint, "_atomic_write", lambda p, d: (_ for _ in ()).throw(OSError(errno.EMFILE, "x")))
    with pytest.raises(CheckpointError, match="no file descriptor free for 0 s .*ulimit -n"):
        atomic_write(tmp_path / "other.json", b"{}")


def test_the_soft_descriptor_limit_is_raised_at_start():
    import resource

    from coteach.runtime.sockets import raise_descriptor_limit

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))
        assert raise_descriptor_limit(4096) == resource.getrlimit(resource.RLIMIT_NOFILE)[0] == min(4096, hard)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
