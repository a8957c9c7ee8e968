"""Host and port helpers for services, benches and tests."""

from __future__ import annotations

import re
import socket


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on `host` now (the caller binds it soon after; a race with another process is possible)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def socket_hostname() -> str:
    """`--id auto`: an actor id from this host's name (one per container in Compose)."""
    return "actor-" + re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:50]
