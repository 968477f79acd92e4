"""A ZMTP-aware guard between a TCP port that strangers can reach and a libzmq socket.

libzmq bounds a frame (MAXMSGSIZE) and a queue in messages (HWM), but not what it holds before a message
is complete: frames with the MORE flag and never a last one are all buffered before the application reads
a byte (248 MiB sent made a coordinator 249 MiB bigger, per connection), and a PUB keeps every distinct
topic a subscriber sends (one trie node per byte: 100,000 random topics, about a GiB). Neither has an
option that bounds it. So the socket listens on a private ipc endpoint, and a :class:`WireGuard` thread
holds the public port: it passes the bytes through both ways unchanged (a CURVE handshake included) and
reads the remote side's ZMTP stream as it goes by (:class:`ZmtpReader`), cutting the connection, before
libzmq sees the bytes, at the first thing a runtime socket never sends or needs:

- a greeting that is not ZMTP 3 with the NULL or CURVE mechanism;
- a frame over ``max_frame_bytes``, a message of more than ``max_frames`` frames or ``max_message_bytes``
  bytes (plaintext: the MORE flags are visible; under CURVE each frame travels in an encrypted MESSAGE box
  with its flags inside, so only the frame bound applies, and only key holders get that far);
- a ZMTP PING or PONG (no runtime socket sends heartbeats: libzmq 4.3.5 aborts on one behind a full
  queue, coteach/runtime/sockets.py), or a command that is not part of a handshake;
- with ``subscribe_topic`` (telemetry): anything but a subscription to a prefix of that topic, or more
  than ``max_subscriptions`` of them.

It also keeps the descriptors: at most ``max_connections`` at once (one more is closed at once), a
connection whose remote side has not finished its part of the handshake within ``handshake_timeout_s``
is closed, and running out of descriptors (EMFILE) pauses accepting instead of failing. The guard's own
memory is bounded: it reads from one side only while the other side's pending bytes are under
``buffer_bytes``.

The guard also works the other way round (``remote="target"``): a socket that connects out (a monitor,
a worker) connects to the guard's private endpoint, the guard dials the remote address, and the remote
side it reads is then the one it dialled.
"""
from __future__ import annotations

import collections
import errno
import os
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

#: Mechanisms a runtime socket speaks (the greeting's mechanism field, NUL-padded to 20 bytes).
MECHANISMS = (b"NULL", b"CURVE")
#: Commands a remote may send: NULL's READY and ERROR, CURVE's handshake, ZMTP 3.1's SUBSCRIBE and CANCEL
#: (from a SUB). Never PING/PONG. (Under CURVE a message frame is a data frame holding a MESSAGE box.)
COMMANDS = frozenset({b"READY", b"ERROR", b"HELLO", b"WELCOME", b"INITIATE", b"SUBSCRIBE", b"CANCEL"})
#: The largest handshake command (READY's or INITIATE's metadata: a socket type and an identity).
MAX_COMMAND_BYTES = 4096
#: What CURVE adds to the frame it carries (the MESSAGE box: name, nonce, MAC, flags).
CURVE_MESSAGE_OVERHEAD = 8 + 8 + 16 + 1
GREETING_BYTES = 64
_CHUNK = 256 * 1024


class GuardViolation(ValueError):
    """What the remote side sent that a runtime socket never sends; ``code`` is short and stable."""

    def __init__(self, code: str, detail: str):
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.offset = 0  # bytes of the chunk fed last that came before the offending frame


@dataclass(frozen=True)
class GuardLimits:
    """What one connection's remote side may send (module docstring)."""

    max_frame_bytes: int
    max_frames: int
    max_message_bytes: int
    max_connections: int = 64
    handshake_timeout_s: float = 5.0
    subscribe_topic: bytes | None = None
    max_subscriptions: int = 16
    buffer_bytes: int = 4 * 1024 * 1024
    then: "GuardLimits | None" = None  # the limits from the second message on (a peer: after WELCOME)


class ZmtpReader:
    """The remote side's ZMTP stream, fed as it arrives; :meth:`feed` raises GuardViolation at the first
    byte that breaks :class:`GuardLimits`. It keeps only headers and small command bodies, never data."""

    def __init__(self, limits: GuardLimits):
        self.limits = limits
        self.handshaken = False  # READY (NULL, or a CURVE server) or INITIATE (a CURVE client) seen
        self.mechanism = b""
        self._buf = bytearray()  # a greeting, a frame header, or a body that is inspected
        self._need = GREETING_BYTES
        self._state = "greeting"
        self._skip = 0  # data bytes of the current frame still to pass unread
        self._flags = 0
        self._frames = 0  # of the message in progress
        self._bytes = 0
        self._subscriptions = 0

    def feed(self, data: bytes | memoryview) -> None:
        """Read the next bytes; a GuardViolation's ``offset`` says how many of them lay before the frame
        that broke a limit (the complete messages before it can still be delivered)."""
        view = memoryview(data)
        boundary = 0  # where the frame being read began, within ``data`` (0: in an earlier chunk)
        done = 0
        try:
            while view:
                if self._skip:
                    n = min(self._skip, len(view))
                    self._skip -= n
                    view, done = view[n:], done + n
                    if not self._skip:
                        boundary = done
                    continue
                take = min(self._need - len(self._buf), len(view))
                self._buf += view[:take]
                view, done = view[take:], done + take
                if len(self._buf) == self._need:
                    self._advance(bytes(self._buf))
                    if self._state == "flags" and not self._skip:
                        boundary = done
        except GuardViolation as exc:
            exc.offset = boundary
            raise

    # -- the state machine ------------------------------------------------------------------------
    def _expect(self, state: str, need: int) -> None:
        self._state, self._need = state, need
        self._buf.clear()

    def _advance(self, got: bytes) -> None:
        if self._state == "greeting":
            self._greeting(got)
            self._expect("flags", 1)
        elif self._state == "flags":
            flags = got[0]
            if flags & 0xF8 or (flags & 0x04 and flags & 0x01):
                raise GuardViolation("framing", f"frame flags {flags:#04x}")
            self._flags = flags
            self._expect("size", 8 if flags & 0x02 else 1)
        elif self._state == "size":
            size = struct.unpack(">Q", got)[0] if len(got) == 8 else got[0]
            self._frame(size)
        elif self._state == "body":
            self._body(got)
            self._expect("flags", 1)

    def _greeting(self, g: bytes) -> None:
        if g[0] != 0xFF or g[9] != 0x7F or g[10] < 3:
            raise GuardViolation("greeting", "not a ZMTP 3 greeting")
        mechanism = g[12:32].rstrip(b"\0")
        if mechanism not in MECHANISMS:
            raise GuardViolation("greeting", f"mechanism {mechanism[:20]!r}")
        self.mechanism = mechanism

    def _frame(self, size: int) -> None:
        lim = self.limits
        if self._flags & 0x04:  # a command: a handshake's, a subscription (all small), never data
            if size > MAX_COMMAND_BYTES or size < 1:
                raise GuardViolation("command_size", f"a command of {size} bytes")
            self._expect("body", size)
            return
        if not self.handshaken:
            raise GuardViolation("order", "a message before the handshake")
        # under CURVE each frame travels as a data frame holding its encrypted box (MESSAGE, nonce, MAC,
        # flags): the MORE flags are inside, so each frame counts as a message of its own
        extra = CURVE_MESSAGE_OVERHEAD if self.mechanism == b"CURVE" else 0
        if size > lim.max_frame_bytes + extra:
            raise GuardViolation("frame_size", f"a frame of {size} bytes")
        self._frames += 1
        self._bytes += size - extra
        if self._frames > lim.max_frames or self._bytes > lim.max_message_bytes:
            raise GuardViolation("message_size", f"a message of {self._frames} frames or more, "
                                                 f"{self._bytes} bytes or more")
        if lim.subscribe_topic is not None:
            if self._flags & 0x01 or size < 1 or size > len(lim.subscribe_topic) + 1:
                raise GuardViolation("subscription", "not a subscription to the telemetry topic")
            self._expect("body", size)
            return
        if not self._flags & 0x01 or extra:  # the message's last frame (under CURVE: every frame)
            self._frames = self._bytes = 0
            if lim.then is not None:
                self.limits = lim.then
        self._skip = size
        self._expect("flags", 1)

    def _body(self, body: bytes) -> None:
        if not self._flags & 0x04:  # a subscription message (ZMTP 3.0): 0x01 or 0x00, then the topic
            self._subscription(body[0], body[1:])
            self._frames = self._bytes = 0
            return
        name = body[1:1 + body[0]]
        if name not in COMMANDS:
            raise GuardViolation("command", f"command {name[:16]!r}")
        if name == b"SUBSCRIBE":
            self._subscription(1, body[1 + body[0]:])
        elif name == b"CANCEL":
            self._subscription(0, body[1 + body[0]:])
        elif name in (b"READY", b"INITIATE"):  # the remote's last handshake command (client: INITIATE)
            self.handshaken = True
            if self.mechanism == b"CURVE" and self.limits.then is not None:
                self.limits = self.limits.then  # encrypted: the first message cannot be told from the others

    def _subscription(self, kind: int, topic: bytes) -> None:
        topic_allowed = self.limits.subscribe_topic
        if topic_allowed is None:
            raise GuardViolation("subscription", "a subscription to a socket that takes none")
        if kind not in (0, 1) or not topic_allowed.startswith(topic):
            raise GuardViolation("subscription", "not a subscription to the telemetry topic")
        self._subscriptions += 1
        if self._subscriptions > self.limits.max_subscriptions:
            raise GuardViolation("subscriptions", f"more than {self.limits.max_subscriptions} subscriptions")


@dataclass(eq=False)
class _Link:
    """One relayed connection: the remote side, the local (libzmq) side, and what each has yet to receive."""

    remote: socket.socket
    local: socket.socket
    reader: ZmtpReader
    opened: float
    open: bool = True
    closing: str | None = None  # a limit was broken: deliver what came before it, then cut (the code)

    def __post_init__(self) -> None:
        self.outbox = {"remote": collections.deque(), "local": collections.deque()}
        self.pending = {"remote": 0, "local": 0}
        self.watching: dict[str, int] = {}

    def sock(self, side: str) -> socket.socket:
        return self.remote if side == "remote" else self.local


_OTHER = {"remote": "local", "local": "remote"}


def _tcp_options(sock: socket.socket, timeout_s: float) -> None:
    """Keepalives and a retransmission limit, as libzmq's own TCP sockets have (sockets.py)."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    idle = max(1, int(timeout_s))
    for name, value in (("TCP_KEEPIDLE", idle), ("TCP_KEEPINTVL", idle), ("TCP_KEEPCNT", 3),
                        ("TCP_USER_TIMEOUT", max(1000, int(timeout_s * 1000))), ("TCP_NODELAY", 1)):
        if hasattr(socket, name):
            sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, name), value)


class WireGuard(threading.Thread):
    """Relays every connection made to ``listen`` to a new connection to ``target``, reading the remote
    side (``remote="accepted"``: the connections made to it; ``"target"``: the ones it makes) with a
    :class:`ZmtpReader` (module docstring). ``listen`` and ``target`` are ``(host, port)`` for TCP or a
    path for a Unix socket; ``counts`` says what it cut and why."""

    def __init__(self, listen: tuple[str, int] | str, target: tuple[str, int] | str, limits: GuardLimits,
                 remote: str = "accepted", tcp_timeout_s: float = 20.0, name: str = "wire-guard"):
        super().__init__(daemon=True, name=name)
        self.limits = limits
        self.target = target
        self.remote_side = remote
        self.tcp_timeout_s = tcp_timeout_s
        self.counts: collections.Counter[str] = collections.Counter()
        self.links: set[_Link] = set()
        self._sel = selectors.DefaultSelector()
        self._stopping = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._paused_until = 0.0
        self._moved = 0.0  # when a byte last moved
        family = socket.AF_UNIX if isinstance(listen, str) else (
            socket.AF_INET6 if ":" in listen[0] else socket.AF_INET)
        self.listener = socket.socket(family, socket.SOCK_STREAM)
        try:
            if family != socket.AF_UNIX:
                self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind(listen)
        except (OSError, OverflowError) as exc:
            for sock in (self.listener, self._wake_r, self._wake_w):
                sock.close()
            self._sel.close()
            raise OSError(getattr(exc, "errno", None) or errno.EINVAL, getattr(exc, "strerror", None) or str(exc)) from None
        self.listener.listen(128)
        self.listener.setblocking(False)
        self.address = self.listener.getsockname()
        self._sel.register(self.listener, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")

    def set_limits(self, limits: GuardLimits) -> None:
        """New limits for every connection from now on, the open ones included (a peer's, once its task
        says what a STEP holds)."""
        self.limits = limits
        for link in list(self.links):
            link.reader.limits = limits

    # -- life cycle ---------------------------------------------------------------------------------
    def close(self, drain_s: float = 0.0) -> None:
        """Stop relaying, close every connection and the listener (idempotent); first, for at most
        ``drain_s``, let what is in flight reach the other side (until no byte moved for 0.1 s)."""
        deadline = time.monotonic() + drain_s
        while self.is_alive() and time.monotonic() < deadline and (
                time.monotonic() - self._moved < 0.1 or any(sum(link.pending.values()) for link in list(self.links))):
            time.sleep(0.02)
        self._stopping.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=5)
        for link in list(self.links):  # a guard that never ran
            self._drop(link, None)
        self._sel.close()
        for sock in (self.listener, self._wake_r, self._wake_w):
            sock.close()
        if isinstance(self.address, str):
            try:
                os.unlink(self.address)
            except OSError:
                pass

    def run(self) -> None:
        try:
            while not self._stopping.is_set():
                for key, events in self._sel.select(timeout=0.25):
                    try:
                        if key.data == "listen":
                            self._accept()
                        elif key.data == "wake":
                            self._wake_r.recv(64)
                        else:
                            link, side = key.data
                            if link.open:
                                self._service(link, side, events)
                    except Exception:  # noqa: BLE001 - one connection's surprise must not end the relaying
                        self.counts["guard_error"] += 1
                        if key.data not in ("listen", "wake"):
                            self._drop(key.data[0], None)
                self._resume_accepting()
                self._expire()
        finally:
            for link in list(self.links):
                self._drop(link, None)

    # -- connections --------------------------------------------------------------------------------
    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                self.counts["descriptors_exhausted"] += 1
                self._sel.unregister(self.listener)  # the backlog waits; nothing fails, nothing spins
                self._paused_until = time.monotonic() + 0.1
                return
            self.counts["accept_failed"] += 1  # ECONNABORTED and the like: that connection only
            return
        if len(self.links) >= self.limits.max_connections:
            self.counts["connections_refused"] += 1
            sock.close()
            return
        try:
            other = self._dial()
        except OSError:
            self.counts["target_unreachable"] += 1
            sock.close()
            return
        remote, local = (sock, other) if self.remote_side == "accepted" else (other, sock)
        try:
            for s in (remote, local):
                s.setblocking(False)
            if remote.family in (socket.AF_INET, socket.AF_INET6):
                _tcp_options(remote, self.tcp_timeout_s)
        except OSError:
            self.counts["accept_failed"] += 1
            remote.close()
            local.close()
            return
        link = _Link(remote, local, ZmtpReader(self.limits), time.monotonic())
        self.links.add(link)
        self._watch(link)
        self.counts["connections"] += 1

    def _resume_accepting(self) -> None:
        if self._paused_until and time.monotonic() >= self._paused_until:
            self._paused_until = 0.0
            self._sel.register(self.listener, selectors.EVENT_READ, "listen")

    def _dial(self) -> socket.socket:
        if isinstance(self.target, str):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        else:
            family = socket.AF_INET6 if ":" in self.target[0] else socket.AF_INET
            sock = socket.socket(family, socket.SOCK_STREAM)
        sock.settimeout(min(2.0, self.tcp_timeout_s))  # the guard's thread waits for it: briefly
        try:
            sock.connect(self.target)
        except (OSError, OverflowError) as exc:
            sock.close()
            raise OSError(str(exc)) from None
        return sock

    def _drop(self, link: _Link, code: str | None) -> None:
        if not link.open:
            return
        link.open = False
        self.links.discard(link)
        if code is not None:
            self.counts[code] += 1
        for side in ("remote", "local"):
            if link.watching.get(side):
                try:
                    self._sel.unregister(link.sock(side))
                except (KeyError, ValueError):
                    pass
            link.sock(side).close()

    def _expire(self) -> None:
        now = time.monotonic()
        for link in list(self.links):
            if not link.reader.handshaken and now - link.opened > self.limits.handshake_timeout_s:
                self._drop(link, "handshake_timeout")

    # -- relaying -----------------------------------------------------------------------------------
    def _service(self, link: _Link, side: str, events: int) -> None:
        """``side``'s socket is ready: send it what it has pending, read from it what the other side has room for."""
        try:
            if events & selectors.EVENT_WRITE:
                self._flush(link, side)
            if events & selectors.EVENT_READ and link.open:
                other = _OTHER[side]
                room = self.limits.buffer_bytes - link.pending[other]
                if room > 0:
                    data = link.sock(side).recv(min(_CHUNK, room))
                    if not data:  # that side hung up: what it sent before still reaches the other side
                        link.closing = link.closing or "eof"
                        link.outbox[side].clear()  # what was still on its way to it never arrives
                        link.pending[side] = 0
                        self._flush(link, other)
                    else:
                        self._moved = time.monotonic()
                        self._relay(link, side, data)
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._drop(link, None)
        if link.open and link.closing and not link.pending["local"] and not link.pending["remote"]:
            self._drop(link, None if link.closing == "eof" else link.closing)
        if link.open:
            self._watch(link)

    def _relay(self, link: _Link, side: str, data: bytes) -> None:
        """Bytes read from ``side`` (the remote's read as ZMTP first), queued and sent to the other side."""
        other = _OTHER[side]
        if side == "remote" and not link.closing:
            try:
                link.reader.feed(data)  # before a byte of it reaches libzmq
            except GuardViolation as exc:  # what came before the offending frame still goes, then the cut
                data = data[:exc.offset]
                link.closing = exc.code
        link.outbox[other].append(data)
        link.pending[other] += len(data)
        self._flush(link, other)

    def _flush(self, link: _Link, side: str) -> None:
        """Send ``side`` what it has yet to receive, as far as it takes it now."""
        queue, sock = link.outbox[side], link.sock(side)
        while queue:
            chunk = queue[0]
            try:
                sent = sock.send(chunk)
            except (BlockingIOError, InterruptedError):
                return
            link.pending[side] -= sent
            if sent < len(chunk):
                queue[0] = chunk[sent:]
                return
            queue.popleft()

    def _watch(self, link: _Link) -> None:
        """Read a side only while the other has room; wait until it is writable while it has bytes pending."""
        for side in ("remote", "local"):
            readable = link.pending[_OTHER[side]] < self.limits.buffer_bytes and not link.closing
            events = (selectors.EVENT_READ if readable else 0) | (selectors.EVENT_WRITE if link.pending[side] else 0)
            if events == link.watching.get(side, 0):
                continue
            sock = link.sock(side)
            if not events:
                self._sel.unregister(sock)
            elif link.watching.get(side):
                self._sel.modify(sock, events, (link, side))
            else:
                self._sel.register(sock, events, (link, side))
            link.watching[side] = events


def private_endpoint(folder: Path, name: str) -> tuple[str, str]:
    """``(path, "ipc://path")`` of a socket named ``name`` in the private folder ``folder``."""
    path = str(Path(folder) / name)
    return path, f"ipc://{path}"


def tcp_address(endpoint: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` (``*`` for every interface, ``[::1]`` bracketed) as a socket address."""
    host, port = endpoint[len("tcp://"):].rsplit(":", 1)
    host = host.strip("[]")
    if host in ("*", ""):
        host = "0.0.0.0"
    return host, 0 if port == "*" else int(port)


__all__ = ["GuardLimits", "GuardViolation", "WireGuard", "ZmtpReader", "private_endpoint", "tcp_address"]
