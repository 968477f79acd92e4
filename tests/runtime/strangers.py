"""A stranger on the coordinator's port, for the hardening tests: a DEALER that is not a member of the
run, sending what a test gives it (in a thread of the test process, never reading unless told)."""
from __future__ import annotations

import threading
import time
from typing import Callable, Iterable, Sequence

import msgpack
import zmq

Frames = Sequence[bytes]


def bad_version_hello() -> bytes:
    from coteach.runtime.protocol import PROTOCOL_VERSION

    return msgpack.packb({"type": "HELLO", "protocol": PROTOCOL_VERSION + 1})


def huge_dim_maps() -> list[bytes]:
    """A MAPS whose one array is empty (0 bytes) but whose dims numpy cannot multiply."""
    header = msgpack.packb({"type": "MAPS", "incarnation": 0, "step": 0,
                            "arrays": [["suspicion", "float16", [0, 2**64 - 1]]]})
    return [header, b""]


class Stranger:
    """Connects to ``endpoint`` and sends ``messages`` (an iterable of frame lists) as fast as its queue
    allows, for at most ``seconds``; with ``rcvhwm=1`` and a small RCVBUF it never reads its replies."""

    def __init__(self, endpoint: str, messages: Callable[[], Iterable[Frames]], seconds: float = 30.0,
                 rcvhwm: int = 1, rcvbuf: int = 1024):
        self.endpoint, self.messages, self.seconds = endpoint, messages, seconds
        self.rcvhwm, self.rcvbuf = rcvhwm, rcvbuf
        self.sent = 0
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="stranger")

    def start(self) -> "Stranger":
        self.thread.start()
        return self

    def _run(self) -> None:
        ctx = zmq.Context()
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, self.rcvhwm)
        sock.setsockopt(zmq.RCVBUF, self.rcvbuf)
        sock.setsockopt(zmq.SNDHWM, 10000)
        try:
            sock.connect(self.endpoint)
            deadline = time.monotonic() + self.seconds
            for frames in self.messages():
                if time.monotonic() > deadline:
                    break
                while True:
                    try:
                        sock.send_multipart(list(frames), flags=zmq.NOBLOCK)
                        self.sent += 1
                        break
                    except zmq.Again:  # the coordinator reads slower than we send: wait a little
                        if time.monotonic() > deadline:
                            break
                        time.sleep(0.001)
        finally:
            sock.close(0)  # unread replies: the kernel resets the connection
            ctx.term()
            self.done.set()

    def join(self, timeout: float = 60.0) -> None:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the stranger did not finish"


def zmtp_client(endpoint: str, socket_type: bytes, timeout_s: float = 10.0):
    """A plain TCP socket that has done a ZMTP 3.0 NULL handshake as ``socket_type`` with ``endpoint``
    (tcp://HOST:PORT): what a stranger who writes its own frames holds (no libzmq to slow it down)."""
    import socket

    from tests.runtime.zmtp_wire import GREETING, _property, zmtp_frame

    host, port = endpoint[len("tcp://"):].rsplit(":", 1)
    sock = socket.create_connection((host, int(port)), timeout=timeout_s)
    sock.sendall(GREETING)
    sock.sendall(zmtp_frame(b"\x05READY" + _property(b"Socket-Type", socket_type), command=True))
    return sock


def subscription_flood(endpoint: str, count: int, size: int, seed: int = 0) -> int:
    """Issue 29's first attack: ``count`` distinct random subscriptions of ``size`` bytes to a telemetry
    publisher (ZMTP 3.0 subscription messages: 0x01 + topic); returns the bytes sent."""
    import random

    from tests.runtime.zmtp_wire import zmtp_frame

    rng = random.Random(seed)
    sock = zmtp_client(endpoint, b"SUB")
    sent = 0
    try:
        batch = bytearray()
        for i in range(count):
            batch += zmtp_frame(b"\x01" + rng.randbytes(size))
            if len(batch) > 1 << 20 or i == count - 1:
                sock.sendall(batch)
                sent += len(batch)
                batch.clear()
    finally:
        sock.close()
    return sent


def unfinished_message(endpoint: str, socket_type: bytes, total: int, frame: int) -> int:
    """Issue 29's second attack: frames of ``frame`` bytes with the MORE flag, never a last one, ``total``
    bytes in all (each frame under the socket's MAXMSGSIZE); returns the bytes sent. The connection is
    left open until the caller closes the socket it returns with the count."""
    import struct

    sock = zmtp_client(endpoint, socket_type)
    body = bytes(frame)
    head = bytes([0x01 | 0x02]) + struct.pack(">Q", frame) if frame > 255 else bytes([0x01, frame])
    one = head + body
    sent = 0
    try:
        while sent < total:
            sock.sendall(one * max(1, min(64, (total - sent) // len(one))))
            sent += len(one) * max(1, min(64, (total - sent) // len(one)))
    except OSError:  # the other side cut the connection: what a bound does
        pass
    return sock, sent


class HostileServer(threading.Thread):
    """A ZMTP 3.0 "server" on a TCP port of this host that answers every connection with its greeting, a
    READY as ``socket_type``, then frames of ``frame`` bytes with the MORE flag and never a last one, up
    to ``total`` bytes (issue 29's second attack from the other side: a publisher against a monitor, an
    impostor coordinator against a worker). ``sent`` holds what each connection took before it ended."""

    def __init__(self, socket_type: bytes, frame: int = 60_000, total: int = 248 * 1024 * 1024):
        import socket

        super().__init__(daemon=True, name="hostile-server")
        self.socket_type, self.frame, self.total = socket_type, frame, total
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.endpoint = f"tcp://127.0.0.1:{self.listener.getsockname()[1]}"
        self.sent: list[int] = []
        self.stopped = threading.Event()

    def run(self) -> None:
        import struct

        from tests.runtime.zmtp_wire import GREETING, _property, zmtp_frame

        self.listener.settimeout(0.2)
        chunk = (bytes([0x03]) + struct.pack(">Q", self.frame) + bytes(self.frame)) * 16
        while not self.stopped.is_set():
            try:
                conn, _ = self.listener.accept()
            except OSError:
                continue
            sent = 0
            try:
                conn.sendall(GREETING + zmtp_frame(b"\x05READY" + _property(b"Socket-Type", self.socket_type),
                                                   command=True))
                while sent < self.total and not self.stopped.is_set():
                    conn.sendall(chunk)
                    sent += len(chunk)
            except OSError:
                pass
            finally:
                conn.close()
                self.sent.append(sent)

    def close(self) -> None:
        self.stopped.set()
        self.join(timeout=5)
        self.listener.close()
