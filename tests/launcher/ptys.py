"""Run a command under a pseudo-terminal (so rich sees a terminal), bounded by a timeout."""
from __future__ import annotations

import fcntl
import os
import select
import signal
import struct
import subprocess
import termios
import time
from typing import Callable, Sequence


def run_in_pty(cmd: Sequence[str], timeout: float, cwd=None, env=None, cols: int = 150, rows: int = 60,
               on_output: Callable[[int, bytes], bool] | None = None) -> tuple[int, str]:
    """Run ``cmd`` with a pty as its stdin/stdout/stderr; returns (exit status, everything it wrote).

    ``on_output(master_fd, output_so_far)`` is called after every read; it may write to the
    terminal (``os.write(master_fd, b"\\x03")`` is a Ctrl-C) and returns True once done with it.
    The whole process group is killed if it runs past ``timeout`` (AssertionError with its output).
    """
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
    env = dict(os.environ if env is None else env, TERM="xterm-256color", COLUMNS=str(cols), LINES=str(rows))
    env.pop("NO_COLOR", None)

    def child_setup() -> None:  # a session of its own with the pty as controlling terminal (Ctrl-C works)
        os.setsid()
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    proc = subprocess.Popen(list(cmd), stdin=slave, stdout=slave, stderr=slave, cwd=cwd, env=env,
                            preexec_fn=child_setup, close_fds=True)
    os.close(slave)
    out = bytearray()
    done_with_output = on_output is None
    deadline = time.monotonic() + timeout
    try:
        while True:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # EIO: the other side is closed
                    chunk = b""
                if not chunk:
                    break
                out += chunk
                if not done_with_output:
                    done_with_output = bool(on_output(master, bytes(out)))
            elif proc.poll() is not None:
                break
            if time.monotonic() > deadline:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
                raise AssertionError(f"{cmd[:4]} still running after {timeout} s; its output:\n"
                                     f"{out.decode(errors='replace')[-4000:]}")
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        os.close(master)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    return proc.returncode, out.decode(errors="replace")
