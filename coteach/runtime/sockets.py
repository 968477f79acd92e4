"""ZeroMQ sockets of the runtime, with the options docs/design.md section 4 decided, and endpoint helpers.

- coordinator: ROUTER with ROUTER_MANDATORY, LINGER 0, bounded HWM, MAXMSGSIZE from what the task's
  peers can send, a send timeout (a member whose queue stays full is a fault), TCP keepalives, the
  retransmission limit below and **no ZMTP heartbeats** (see below); ROUTER_HANDOVER only without CURVE (see
  :func:`coordinator_socket`);
- peer: DEALER with IMMEDIATE, LINGER 0, TCP keepalives, a retransmission limit (TCP_MAXRT: a connection
  whose data goes unacknowledged for the heartbeat timeout is dropped and dialled again) and reconnect
  back-off, and **no ZMTP heartbeats** (see below);
- telemetry: PUB sockets receive only subscriptions, so their MAXMSGSIZE is tiny (:func:`telemetry_pub`);
- CURVE (optional): the coordinator is a CURVE server whose ZAP handler admits only allow-listed
  client keys (:mod:`coteach.runtime.security`); ZAP is enforced (ZAP_ENFORCE_DOMAIN).

Why no socket of the runtime sends ZMTP heartbeats: libzmq 4.3.5 (the newest release) aborts the process
with ``Assertion failed: !_io_error (src/stream_engine_base.cpp:310)`` when a connection whose input is
stopped (its receive pipe is full: the other side sends faster than the application reads) is closed by
the other side, and the engine then writes: ``in_event`` on the hang-up sets ``_io_error`` without
tearing the engine down, and a write follows through one of two unguarded paths (libzmq issue 4841; the
proposed patch, PR 4852, was not merged):

1. the connection's own ZMTP heartbeat timer fires (``timer_event`` -> ``out_event``): hence no
   HEARTBEAT_IVL on the ROUTER;
2. the application reads the full pipe, the engine decodes the bytes it had buffered, and one of them is
   the other side's ZMTP PING, which is answered at once (``process_heartbeat_message`` -> ``out_event``):
   hence no HEARTBEAT_IVL on the peers either. This one aborted a coordinator when a link came back after
   an outage: the application PINGs a peer's heartbeat socket had queued meanwhile arrived at once (more
   than the ROUTER's RCVHWM), the peer's ZMTP PINGs sat behind them, and the peer then hung up.

``tests/runtime/test_zmtp_abort.py`` shows both sides: a PING behind a full pipe and a hang-up abort a
bare ROUTER; a peer socket flooding the coordinator's socket and hanging up does not. Peer liveness is
the application's PING on every peer's ``/hb`` socket; dead TCP connections are dropped by kernel
keepalives and the retransmission limit. Without CURVE a stranger speaking ZMTP can still send PINGs
(docs/security.md says what that leaves open); with CURVE a PING is processed only after a handshake
that ZAP admits.
"""
from __future__ import annotations

import ipaddress
import os
import socket as pysocket
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

import zmq

from coteach.runtime import protocol

#: The largest frame a peer accepts: one array, WELCOME's config or a header (MAXMSGSIZE is per frame).
PEER_MAX_FRAME = max(protocol.MAX_ARRAY_BYTES, protocol.MAX_CONFIG_BYTES, protocol.MAX_HEADER_BYTES)
#: The ZAP domain of the coordinator's CURVE server (the authenticator answers for it).
ZAP_DOMAIN = "coteach"
#: What a telemetry PUB socket may receive: a subscription (ZMTP 3.0: one byte plus the topic).
TELEMETRY_MAX_SUBSCRIPTION = 256


@dataclass(frozen=True)
class CurveKeys:
    """A CURVE key pair (z85 bytes) and, for clients, the server's public key."""

    public: bytes
    secret: bytes
    server_public: bytes | None = None


def _keepalive(sock: zmq.Socket, timeout_s: float) -> None:
    idle = max(1, int(timeout_s))
    sock.setsockopt(zmq.TCP_KEEPALIVE, 1)
    sock.setsockopt(zmq.TCP_KEEPALIVE_IDLE, idle)
    sock.setsockopt(zmq.TCP_KEEPALIVE_INTVL, idle)
    sock.setsockopt(zmq.TCP_KEEPALIVE_CNT, 3)


def _retransmit_limit(sock: zmq.Socket, timeout_s: float) -> None:
    """TCP_MAXRT (TCP_USER_TIMEOUT on Linux): data unacknowledged for ``timeout_s`` drops the connection."""
    sock.setsockopt(zmq.TCP_MAXRT, max(1000, int(timeout_s * 1000)))


def coordinator_socket(ctx: zmq.Context, endpoint: str, peers: int, timeout_s: float, max_frame: int,
                       curve: CurveKeys | None = None) -> zmq.Socket:
    """The coordinator's ROUTER. ``max_frame``: the largest frame a peer legitimately sends (its
    biggest teaching map, at least a header); ``timeout_s``: how long a blocking send may wait."""
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
    # ROUTER_HANDOVER: a new connection with a routing id in use takes it over (and the messages sent
    # to it). With CURVE it is off, so that a member holding a valid key cannot take over another
    # member's routing id: libzmq then keeps the first connection and never reads a duplicate's
    # messages (router_t::identify_peer; the duplicate is an anonymous pipe from then on). Nothing
    # relies on handover: every peer process picks a fresh routing id (host:pid:nonce), a restart or a
    # supervisor starts new processes, and a peer whose connection was dead for long enough that its
    # libzmq gives up on it (unacknowledged for runtime.heartbeat_timeout_s: TCP_MAXRT) and reconnects
    # under the same id has missed its heartbeats for about as long: it is faulted, and its successor
    # process after the restart has a new id (docs/security.md; tests/runtime/test_security.py).
    # Without CURVE the port is the only gate, and handover lets a reconnect take its id back at once.
    sock.setsockopt(zmq.ROUTER_HANDOVER, 0 if curve is not None else 1)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDHWM, max(16, 8 * peers))
    sock.setsockopt(zmq.RCVHWM, max(16, 8 * peers))
    sock.setsockopt(zmq.MAXMSGSIZE, max(int(max_frame), protocol.MAX_HEADER_BYTES))
    sock.setsockopt(zmq.SNDTIMEO, max(1, int(timeout_s * 1000)))
    _keepalive(sock, timeout_s)
    _retransmit_limit(sock, timeout_s)
    if curve is not None:
        sock.setsockopt(zmq.CURVE_SERVER, 1)
        sock.setsockopt(zmq.CURVE_SECRETKEY, curve.secret)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, curve.public)
        sock.setsockopt(zmq.ZAP_DOMAIN, ZAP_DOMAIN.encode())
        sock.setsockopt(zmq.ZAP_ENFORCE_DOMAIN, 1)  # no ZAP handler: no connection (never allow-all)
    sock.bind(endpoint)
    return sock


def telemetry_pub(ctx: zmq.Context, sndhwm: int, linger_ms: int) -> zmq.Socket:
    """A telemetry PUB socket (not bound yet): it only ever receives subscriptions, so MAXMSGSIZE is tiny."""
    sock = ctx.socket(zmq.PUB)
    sock.setsockopt(zmq.SNDHWM, sndhwm)
    sock.setsockopt(zmq.LINGER, linger_ms)
    sock.setsockopt(zmq.MAXMSGSIZE, TELEMETRY_MAX_SUBSCRIPTION)
    return sock


def peer_socket(ctx: zmq.Context, endpoint: str, routing_id: bytes, timeout_s: float,
                curve: CurveKeys | None = None, max_frame: int = PEER_MAX_FRAME) -> zmq.Socket:
    """A peer's DEALER (its heartbeat socket receives nothing: pass ``max_frame`` = a header).
    ``timeout_s``: the heartbeat timeout, after which an unacknowledged connection is dropped and dialled again."""
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.ROUTING_ID, routing_id)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.IMMEDIATE, 1)
    sock.setsockopt(zmq.MAXMSGSIZE, max_frame)
    sock.setsockopt(zmq.RECONNECT_IVL, 100)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, 2000)
    _keepalive(sock, timeout_s)
    _retransmit_limit(sock, timeout_s)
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


def is_private_ipc(path: str) -> bool:
    """Whether an ipc socket at ``path`` lies inside a private folder: one of the folders it is in (links
    resolved, as the kernel resolves them) is owned by this user and has no group or other access, as
    :func:`private_ipc_dir` makes it, so that no other user of this host can reach the socket. An
    abstract socket (``@name``) has no folder: anyone on this host can connect to it."""
    if not path or path.startswith("@"):
        return False
    folder = Path(os.path.realpath(os.path.dirname(os.path.abspath(path))))
    for candidate in (folder, *folder.parents):
        try:
            st = os.stat(candidate)
        except FileNotFoundError:  # not made yet: what matters is the folder it will be made in
            continue
        except OSError:
            return False
        if stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and st.st_mode & 0o077 == 0:
            return True
    return False


def is_loopback(endpoint: str) -> bool:
    """Whether ``endpoint`` is private to this host: inproc, tcp on a loopback address, or ipc inside a
    private folder (:func:`is_private_ipc`; an ipc socket elsewhere, /tmp/x.sock, is anyone's on this host)."""
    if endpoint.startswith("ipc://"):
        return is_private_ipc(endpoint[len("ipc://"):])
    if not endpoint.startswith("tcp://"):
        return endpoint.startswith("inproc://")
    host = endpoint[len("tcp://"):].rsplit(":", 1)[0].strip("[]")
    if ";" in host:  # tcp://SOURCE;DEST: the bound side is the last
        host = host.rsplit(";", 1)[1]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # "*", an interface name, a host name: may be reachable from elsewhere
        return False


def connect_address(bind: str) -> str:
    """The address a local peer connects to for a coordinator bound at ``bind``."""
    return bind.replace("tcp://0.0.0.0:", "tcp://127.0.0.1:").replace("tcp://*:", "tcp://127.0.0.1:")
