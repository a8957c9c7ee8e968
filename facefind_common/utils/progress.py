"""One progress line per interval in every service's log, so `docker compose logs` shows what it does.

    progress = ProgressLine("learner", every_s=cfg.progress_every)
    ...
    if progress.due():
        progress.emit(updates=1200, updates_per_s=16.2, loss=0.0123)
    # -> "learner: updates 1200  updates/s 16.2  loss 0.0123"

Every service takes `--progress-every SECONDS` (default 30; 0 turns the line off) via `add_progress_flag`.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import TextIO

DEFAULT_EVERY_S = 30.0


def add_progress_flag(parser: argparse.ArgumentParser, default: float = DEFAULT_EVERY_S) -> None:
    parser.add_argument("--progress-every", type=_seconds, default=default, metavar="SECONDS",
                        help=f"print one progress line to the log every this many seconds (default {default:g}; "
                             "0: never)")


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds >= 0, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a number of seconds >= 0, got {text!r}")
    return value


def format_value(value: object) -> str:
    if isinstance(value, bool) or not isinstance(value, float):
        return str(value)
    if math.isnan(value):
        return "-"
    if value != 0 and (abs(value) < 0.01 or abs(value) >= 1e6):
        return f"{value:.3g}"
    return f"{value:.4f}" if abs(value) < 1 else f"{value:.1f}"


class ProgressLine:
    """Prints `name: key value  key value ...` at most once per `every_s` (never when every_s is 0)."""

    def __init__(self, name: str, every_s: float = DEFAULT_EVERY_S, stream: TextIO | None = None):
        self.name = name
        self.every_s = every_s
        self.stream = stream
        self._last = time.monotonic()

    def due(self, now: float | None = None) -> bool:
        if self.every_s <= 0:
            return False
        return (time.monotonic() if now is None else now) - self._last >= self.every_s

    def emit(self, **figures: object) -> str:
        """Prints the line now (whether due or not) and restarts the interval. Keys: '_' reads as '/' after
        'per' (updates_per_s -> updates/s)."""
        self._last = time.monotonic()
        parts = [f"{k.replace('_per_', '/')} {format_value(v)}" for k, v in figures.items()]
        line = f"{self.name}: " + "  ".join(parts)
        print(line, file=self.stream or sys.stdout, flush=True)
        return line
