"""Supervision for `facefind up`, like Compose's `restart: unless-stopped`: a child that dies is started again.

    sup = Supervisor(RestartPolicy())
    sup.start("learner", argv, log_path, env)
    while running:
        sup.poll()              # restarts whatever died once its back-off has passed
        if sup.crash_loop: ...  # a child died too often: end the run, sup.crash_loop names it
    sup.stop(["learner", ...])

Back-off: the first restart waits `backoff_initial_s`, each further one twice as long, at most `backoff_max_s`;
a child that ran `stable_after_s` before it died starts again from `backoff_initial_s` (a crash a day must
not wait 30 s). Whatever the exit status, a dead child is restarted (unless-stopped: only the operator stops
services), except that `crash_loop_restarts` restarts within `crash_loop_window_s` of one child end the run:
a service that cannot start (bad flag, missing file) would otherwise restart for ever and hide the cause.
"""

from __future__ import annotations

import json
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from facefind_common.utils.procs import Child, log_tail, stop_all


@dataclass
class RestartPolicy:
    backoff_initial_s: float = 1.0
    backoff_max_s: float = 30.0
    stable_after_s: float = 60.0  # a child that ran this long before dying restarts after backoff_initial_s
    crash_loop_restarts: int = 5  # this many restarts of one child within the window, then one more death:
    crash_loop_window_s: float = 60.0  # the run ends (a crash loop)


@dataclass
class Supervised:
    """One service: its command line and its history. `child` is the current process (None while waiting)."""

    name: str
    argv: list[str]
    log: Path | None
    env: dict | None
    nice: int = 0  # CPU niceness added to each of its processes (procs.Child)
    child: Child | None = None
    started: float = 0.0  # time.monotonic() of the current process's start
    restarts: int = 0
    last_rc: int | None = None
    last_restart: float | None = None  # time.time() of the latest restart
    backoff_s: float = 0.0  # the wait before the next restart
    restart_at: float | None = None  # time.monotonic() when the pending restart is due
    recent: deque = field(default_factory=deque)  # time.monotonic() of the restarts inside the window

    def summary(self) -> dict:
        alive = self.child is not None and self.child.alive
        return {"pid": self.child.proc.pid if alive else None, "alive": alive, "restarts": self.restarts,
                "last_rc": self.last_rc, "last_restart": self.last_restart}


class Supervisor:
    def __init__(self, policy: RestartPolicy | None = None, log: Callable[[str], None] = print,
                 state_file: Path | None = None):
        """`state_file`: rewritten (atomically) at every start, death and restart with `summary()`: the pids,
        for operators and tests."""
        self.policy = policy or RestartPolicy()
        self.log = log
        self.state_file = state_file
        self.services: dict[str, Supervised] = {}
        self.crash_loop: str | None = None  # the name of the child whose crash loop ended the run

    def start(self, name: str, argv: list[str], log: Path | None = None, env: dict | None = None,
              nice: int = 0) -> Child:
        s = self.services[name] = Supervised(name, argv, log, env, nice, backoff_s=self.policy.backoff_initial_s)
        s.child, s.started = Child(name, argv, log, env=env, nice=nice), time.monotonic()
        self._save_state()
        return s.child

    def poll(self, now: float | None = None) -> None:
        """Notices dead children, schedules their restarts, starts those that are due. Sets crash_loop."""
        now = time.monotonic() if now is None else now
        p = self.policy
        changed = False
        for s in self.services.values():
            if s.child is not None and not s.child.alive:
                changed = True
                s.last_rc = s.child.proc.returncode
                s.child.stop(0.1)  # reaps and closes its log file
                s.child = None
                while s.recent and now - s.recent[0] > p.crash_loop_window_s:
                    s.recent.popleft()
                if len(s.recent) >= p.crash_loop_restarts:
                    self.crash_loop = self.crash_loop or s.name
                    self.log(f"facefind up: {s.name} exited (rc {s.last_rc}) after {len(s.recent)} restarts in "
                             f"{p.crash_loop_window_s:.0f} s: a crash loop")
                    continue
                if now - s.started >= p.stable_after_s:
                    s.backoff_s = p.backoff_initial_s
                s.restart_at = now + s.backoff_s
                tail = "".join(f"\n    | {x}" for x in log_tail(s.log, 3).splitlines())
                self.log(f"facefind up: {s.name} exited (rc {s.last_rc}); restarting in {s.backoff_s:g} s; "
                         f"its log ends:{tail or ' (empty)'}")
                s.backoff_s = min(p.backoff_max_s, s.backoff_s * 2)
            if s.child is None and s.restart_at is not None and now >= s.restart_at and self.crash_loop is None:
                s.restart_at = None
                s.restarts += 1
                s.recent.append(now)
                s.last_restart = time.time()
                s.child, s.started = Child(s.name, s.argv, s.log, env=s.env, nice=s.nice), now
                self.log(f"facefind up: restarted {s.name} (restart {s.restarts})")
                changed = True
        if changed:
            self._save_state()

    def _save_state(self) -> None:
        if self.state_file is not None:
            tmp = self.state_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.summary(), indent=2))
            os.replace(tmp, self.state_file)

    def restarts(self) -> dict[str, int]:
        return {name: s.restarts for name, s in self.services.items()}

    def summary(self) -> dict[str, dict]:
        return {name: s.summary() for name, s in self.services.items()}

    def tail(self, name: str, n: int = 20) -> str:
        """The last n lines of a child's log (it may have died since)."""
        return log_tail(self.services[name].log, n)

    def stop(self, names: list[str], timeout: float = 10.0) -> None:
        """SIGTERM to these children together, SIGKILL after `timeout`; none of them is restarted after."""
        chosen = [self.services[n] for n in names if n in self.services]
        for s in chosen:
            s.restart_at = None
        stop_all([s.child for s in chosen if s.child is not None], timeout=timeout)
        self._save_state()

    def stop_all(self, last: tuple[str, ...] = ("router",), timeout: float = 20.0) -> None:
        """Every child, those named in `last` after the others (the router: services leave it cleanly)."""
        self.stop([n for n in self.services if n not in last], timeout)
        self.stop([n for n in self.services if n in last], min(timeout, 5.0))

