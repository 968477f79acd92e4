"""Wire-level helpers for tests/runtime/test_zmtp_abort.py, run as child processes (a libzmq abort must
not take the test process with it):

- ``python -m tests.runtime.zmtp_wire raw-flood [--pings]``: a bare ROUTER that does not read, and a
  ZMTP 3.0 client written by hand (a plain TCP socket) that floods it with messages, each followed by a
  ZMTP PING command when ``--pings``, then resets the connection; then the ROUTER reads what it holds;
- ``python -m tests.runtime.zmtp_wire held-link``: the coordinator's ROUTER and a peer's heartbeat
  DEALER (the runtime's own socket factories) joined through a TCP relay that models a link outage:
  it passes both directions, then holds the peer's bytes for a while, delivers them at once (as a link
  that comes back does), and closes both sides (the peer hangs up).

Each prints ``survived, read N`` and exits 0 if the ROUTER's process lives through it.
"""
from __future__ import annotations

import argparse
import socket
import struct
import threading
import time

import zmq

from coteach.runtime import protocol
from coteach.runtime.sockets import coordinator_socket, peer_socket

#: ZMTP 3.0 greeting of a NULL-mechanism client: signature, version 3.0, "NULL", as-server 0, filler.
GREETING = b"\xff" + b"\x00" * 8 + b"\x7f" + bytes([3, 0]) + b"NULL".ljust(20, b"\x00") + b"\x00" + b"\x00" * 31


def zmtp_frame(body: bytes, command: bool = False) -> bytes:
    """One ZMTP 3.0 frame (the last of its message)."""
    flags = 0x04 if command else 0x00
    if len(body) > 255:
        return bytes([flags | 0x02]) + struct.pack(">Q", len(body)) + body
    return bytes([flags, len(body)]) + body


def _property(name: bytes, value: bytes) -> bytes:
    return bytes([len(name)]) + name + struct.pack(">I", len(value)) + value


READY = zmtp_frame(b"\x05READY" + _property(b"Socket-Type", b"DEALER") + _property(b"Identity", b"raw"), True)
PING = zmtp_frame(b"\x04PING" + struct.pack(">H", 0), command=True)


def _drain(router: zmq.Socket) -> int:
    got = 0
    while router.poll(1000):
        router.recv_multipart()
        got += 1
    return got


def raw_flood(pings: bool, messages: int = 2000) -> int:
    ctx = zmq.Context()
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.RCVHWM, 16)
    router.setsockopt(zmq.LINGER, 0)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    sock = socket.create_connection(("127.0.0.1", port))
    sock.sendall(GREETING + READY)
    seen = b""  # the ROUTER's greeting and READY: only then is the handshake over on its side
    while not seen.endswith(b"Identity\x00\x00\x00\x00"):
        chunk = sock.recv(4096)
        if not chunk:
            raise SystemExit("the ROUTER closed the connection during the handshake")
        seen += chunk
    sock.sendall(b"".join(zmtp_frame(b"x" * 40) + (PING if pings else b"") for _ in range(messages)))
    time.sleep(0.5)  # the ROUTER's pipe fills (RCVHWM 16) and its engine stops reading
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()  # a reset
    time.sleep(0.5)
    return _drain(router)


class HeldLink(threading.Thread):
    """A TCP relay from ``listen`` to ``target``: both directions pass until ``hold_after_s``, then the
    client's bytes are held for ``hold_s`` and delivered in one write, and both sides are closed."""

    def __init__(self, target: int, hold_after_s: float, hold_s: float):
        super().__init__(daemon=True, name="held-link")
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.target, self.hold_after_s, self.hold_s = target, hold_after_s, hold_s
        self.held = 0

    def run(self) -> None:
        client, _ = self.server.accept()
        upstream = socket.create_connection(("127.0.0.1", self.target))
        for s in (client, upstream):
            s.settimeout(0.01)
        start, held = time.monotonic(), b""
        while time.monotonic() < start + self.hold_after_s + self.hold_s:
            holding = time.monotonic() >= start + self.hold_after_s
            for src, dst in ((client, upstream), (upstream, client)):
                try:
                    data = src.recv(65536)
                except socket.timeout:
                    continue
                if src is client and holding:
                    held += data
                else:
                    dst.sendall(data)
        self.held = len(held)
        upstream.sendall(held)  # the link is back: what was queued meanwhile arrives at once
        time.sleep(0.2)
        client.close()  # and the peer hangs up (it was stopped, or its process ended)
        upstream.close()


def held_link(ping_interval_s: float = 0.01, hold_after_s: float = 0.5, hold_s: float = 1.5) -> int:
    ctx = zmq.Context()
    probe = socket.create_server(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    router = coordinator_socket(ctx, f"tcp://127.0.0.1:{port}", peers=2, timeout_s=5.0,
                                max_frame=protocol.MAX_HEADER_BYTES)
    link = HeldLink(port, hold_after_s, hold_s)
    link.start()
    heartbeat = peer_socket(ctx, f"tcp://127.0.0.1:{link.port}", b"peer/hb", 5.0,
                            max_frame=protocol.MAX_HEADER_BYTES)
    deadline = time.monotonic() + hold_after_s + hold_s
    seq = 0
    while time.monotonic() < deadline:  # the application's heartbeats, as coteach.runtime.peer_process sends
        try:
            heartbeat.send_multipart(protocol.ping(seq), flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            pass
        seq += 1
        if seq <= 5:  # the ROUTER reads the first few (the link is up), then is busy until the end
            while router.poll(0):
                router.recv_multipart()
        time.sleep(ping_interval_s)
    link.join(10)
    time.sleep(0.5)
    return _drain(router)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("case", choices=["raw-flood", "held-link"])
    parser.add_argument("--pings", action="store_true")
    args = parser.parse_args()
    got = raw_flood(args.pings) if args.case == "raw-flood" else held_link()
    print(f"survived, read {got}", flush=True)


if __name__ == "__main__":
    main()
