"""ZeroMQ sockets of the runtime, with the options DESIGN section 4 decided, and endpoint helpers.

- coordinator: ROUTER with ROUTER_MANDATORY, ROUTER_HANDOVER, LINGER 0, bounded HWM and MAXMSGSIZE,
  ZMTP heartbeats; telemetry on a separate PUB socket;
- peer: DEALER with IMMEDIATE, LINGER 0, ZMTP heartbeats and reconnect back-off.
- CURVE (optional): the coordinator is a CURVE server whose ZAP handler admits only allow-listed
  client keys (:mod:`coteach.runtime.security`).
"""
from __future__ import annotations

import os
import socket as pysocket
import tempfile
from dataclasses import dataclass
from pathlib import Path

import zmq

from coteach.runtime import protocol

MAX_MESSAGE_BYTES = protocol.MAX_MESSAGE_BYTES + 64 * 1024


@dataclass(frozen=True)
class CurveKeys:
    """A CURVE key pair (z85 bytes) and, for clients, the server's public key."""

    public: bytes
    secret: bytes
    server_public: bytes | None = None


def _heartbeats(sock: zmq.Socket, ivl_s: float, timeout_s: float) -> None:
    sock.setsockopt(zmq.HEARTBEAT_IVL, max(1, int(ivl_s * 1000)))
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, max(1, int(timeout_s * 1000)))
    sock.setsockopt(zmq.HEARTBEAT_TTL, max(100, int(timeout_s * 1000)))


def coordinator_socket(ctx: zmq.Context, endpoint: str, peers: int, ivl_s: float, timeout_s: float,
                       curve: CurveKeys | None = None) -> zmq.Socket:
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
    sock.setsockopt(zmq.ROUTER_HANDOVER, 1)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDHWM, max(16, 8 * peers))
    sock.setsockopt(zmq.RCVHWM, max(16, 8 * peers))
    sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
    _heartbeats(sock, ivl_s, timeout_s)
    if curve is not None:
        sock.setsockopt(zmq.CURVE_SERVER, 1)
        sock.setsockopt(zmq.CURVE_SECRETKEY, curve.secret)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, curve.public)
    sock.bind(endpoint)
    return sock


def peer_socket(ctx: zmq.Context, endpoint: str, routing_id: bytes, ivl_s: float, timeout_s: float,
                curve: CurveKeys | None = None) -> zmq.Socket:
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.ROUTING_ID, routing_id)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.IMMEDIATE, 1)
    sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
    sock.setsockopt(zmq.RECONNECT_IVL, 100)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, 2000)
    _heartbeats(sock, ivl_s, timeout_s)
    if curve is not None:
        assert curve.server_public is not None, "a CURVE client needs the server's public key"
        sock.setsockopt(zmq.CURVE_SERVERKEY, curve.server_public)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, curve.public)
        sock.setsockopt(zmq.CURVE_SECRETKEY, curve.secret)
    sock.connect(endpoint)
    return sock


def private_ipc_dir() -> Path:
    """A fresh 0700 directory for ipc sockets (other users cannot connect)."""
    path = Path(tempfile.mkdtemp(prefix="coteach-"))
    os.chmod(path, 0o700)
    return path


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with pysocket.socket(pysocket.AF_INET, pysocket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def connect_address(bind: str) -> str:
    """The address a local peer connects to for a coordinator bound at ``bind``."""
    return bind.replace("tcp://0.0.0.0:", "tcp://127.0.0.1:").replace("tcp://*:", "tcp://127.0.0.1:")
