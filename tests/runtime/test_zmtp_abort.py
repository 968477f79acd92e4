"""The libzmq 4.3.5 abort (``Assertion failed: !_io_error``, src/stream_engine_base.cpp:310) and why the
runtime's sockets cannot reach it: no ZMTP heartbeats anywhere (coteach/runtime/sockets.py has the
mechanism). Each case runs in a child process (tests/runtime/zmtp_wire.py), since an abort ends it."""
from __future__ import annotations

import signal
import subprocess
import sys

import zmq

from coteach.runtime import protocol
from coteach.runtime.sockets import coordinator_socket, peer_socket
from tests.launcher.procs import ROOT

ASSERTION = "!_io_error"


def _child(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tests.runtime.zmtp_wire", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_a_zmtp_ping_behind_a_full_pipe_then_a_reset_aborts_libzmq():
    """The hazard itself, so that a libzmq that fixes it shows here (the peers could then use ZMTP
    heartbeats again): a bare ROUTER, a flood with a PING after every message, a reset."""
    done = _child("raw-flood", "--pings")
    assert done.returncode == -signal.SIGABRT and ASSERTION in done.stderr, (
        f"libzmq {zmq.zmq_version()} no longer aborts on a PING behind a full pipe (exit {done.returncode}, "
        f"{done.stderr[-300:]!r}): the comment in coteach/runtime/sockets.py and docs/security.md are out of date")


def test_the_same_flood_without_pings_is_read_and_dropped():
    done = _child("raw-flood")
    assert done.returncode == 0, done.stderr[-500:]
    assert int(done.stdout.split()[-1]) >= 16  # at least what the full pipe held before the reset


def test_a_link_that_comes_back_and_a_peer_that_hangs_up_do_not_abort_the_coordinator_socket():
    """The sequence that aborted a coordinator in test_across_namespaces (a link down, a restart, the
    cut peer back): a peer's heartbeat socket queues application PINGs while its link is held, the link
    delivers them at once (more than the ROUTER's RCVHWM: its input stops), then the peer hangs up. With
    ZMTP heartbeats on the peer's socket (as before) this aborted 3 times in 3; without, never."""
    done = _child("held-link")
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-500:]}"
    assert int(done.stdout.split()[-1]) > 16  # the held heartbeats arrived, more than the pipe holds


def test_no_runtime_socket_sends_zmtp_heartbeats_and_dead_connections_still_end():
    ctx = zmq.Context()
    try:
        router = coordinator_socket(ctx, "tcp://127.0.0.1:*", peers=2, timeout_s=7.0,
                                    max_frame=protocol.MAX_HEADER_BYTES)
        dealer = peer_socket(ctx, router.getsockopt(zmq.LAST_ENDPOINT).decode(), b"p", 7.0)
        for sock in (router, dealer):
            assert sock.getsockopt(zmq.HEARTBEAT_IVL) == 0
            assert sock.getsockopt(zmq.TCP_KEEPALIVE) == 1
            assert sock.getsockopt(zmq.TCP_MAXRT) == 7000  # unacknowledged for the heartbeat timeout: dropped
        router.close(0)
        dealer.close(0)
    finally:
        ctx.term()
