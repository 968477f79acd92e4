"""SIGTERM is Ctrl-C: the signals that ask a run to stop gracefully, and the exit status each gives.

Slurm's time limit and preemption, torchrun stopping a gang, a Kubernetes eviction and ``docker stop``
send SIGTERM; a terminal sends SIGINT. Both mean the same to a run: finish the step in progress,
checkpoint it, stop every peer, and exit with ``128 + signal`` (130 for SIGINT, 143 for SIGTERM), so that
``--resume`` continues the same trace. :class:`GracefulStop` holds that rule for one stretch of code.
"""
from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import TracebackType

#: The signals that stop a run gracefully.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_status(signum: int | None) -> int:
    """The exit status of a run stopped by ``signum`` (None: stopped by a request, as by Ctrl-C): 130 or 143."""
    return 128 + int(signum or signal.SIGINT)


def signal_name(signum: int | None) -> str:
    """``SIGTERM``, ``SIGINT`` (None), or the number of a signal Python does not name."""
    try:
        return signal.Signals(int(signum or signal.SIGINT)).name
    except ValueError:
        return f"signal {signum}"


class Terminated(KeyboardInterrupt):
    """SIGTERM outside a :class:`GracefulStop`: unwinds like Ctrl-C (``finally`` blocks run), exit 143."""

    signum = signal.SIGTERM


def raise_on_sigterm() -> None:
    """Make SIGTERM raise :class:`Terminated` in the main thread (a command's default outside training)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


class GracefulStop:
    """While active (main thread only; elsewhere a no-op), SIGINT and SIGTERM call ``on_stop(signum)``
    instead of their usual action; ``signum`` keeps the first one received. The previous handlers come
    back on exit."""

    def __init__(self, on_stop: Callable[[int], None]):
        self._on_stop = on_stop
        self._previous: dict[int, object] = {}
        self.signum: int | None = None

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is None:
            self.signum = signum
        self._on_stop(signum)

    def __enter__(self) -> "GracefulStop":
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in STOP_SIGNALS}
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous = {}
