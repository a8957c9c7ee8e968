"""Child processes for `facefind up` and the tests: start a service command line, stop it, never orphan it.

Services run as separate interpreters (`python -m services.<name> ...`), exactly the command lines that
compose.yaml runs, so every compose command is exercised locally. Children get PR_SET_PDEATHSIG, so even a
SIGKILLed parent leaves no orphans behind.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

_PR_SET_PDEATHSIG = 1


def _die_with_parent(nice: int = 0) -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if nice:
        os.nice(nice)


class Child:
    """`nice`: added to the child's CPU niceness (0: the parent's), for services that should only take what
    the others leave. `own_session`: the child leaves the terminal's process group, so a Ctrl-C reaches only
    the parent, which then stops it in its own time (`facefind find` stops the camera before its emulator)."""

    def __init__(self, name: str, argv: list[str], log: Path | None = None, env: dict | None = None,
                 nice: int = 0, own_session: bool = False):
        self.name = name
        self.argv = argv
        self.nice = nice
        self.log_path = log
        self._log = open(log, "ab") if log else subprocess.DEVNULL
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=full_env, preexec_fn=functools.partial(_die_with_parent, nice),
                                     start_new_session=own_session)

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive:
            self.proc.send_signal(sig)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait, then SIGKILL. Returns the exit code."""
        self.signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(5)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        return rc

    def tail(self, n: int = 20) -> str:
        return log_tail(self.log_path, n)


def log_tail(path: Path | None, n: int = 20) -> str:
    """The last n lines of a log file ("" when there is none)."""
    if not path or not path.exists():
        return ""
    with open(path, "rb") as f:  # the end only: a service's log grows for hours
        f.seek(max(0, f.seek(0, os.SEEK_END) - 64 * 1024))
        text = f.read().decode(errors="replace")
    return "\n".join(text.splitlines()[-n:])


def service_argv(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def stop_all(children: list[Child], timeout: float = 10.0) -> None:
    for c in children:
        c.signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for c in children:
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait(5)
        if c._log is not subprocess.DEVNULL:
            c._log.close()
