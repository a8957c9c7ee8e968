"""Loopback helpers shared by the tests that start processes and Zenoh sessions."""

from __future__ import annotations

import time
from collections.abc import Callable

from facefind_common.utils.net import free_port  # noqa: F401 - the tests' one free_port


def wait_until(condition: Callable[[], bool], timeout: float, what: str) -> None:
    """Polls `condition` until it holds; fails the test after `timeout` seconds (no sleep-and-hope)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        time.sleep(0.01)


def wait_for(predicate: Callable[[], object], timeout: float, what: str, step: float = 0.1):
    """Polls `predicate` until it returns something truthy and returns that; fails the test after `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"not within {timeout:.0f} s: {what}")
