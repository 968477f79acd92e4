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
    return msgpack.packb({"type": "HELLO", "protocol": 2})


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
