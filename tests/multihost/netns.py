"""Three "hosts" as Linux network namespaces joined by veth pairs, and their removal whatever happens.

    A (10.213.1.1) ==veth== (10.213.1.2) B (10.213.2.2) ==veth== (10.213.2.3) C

Addresses lie in 10.213.0.0/16 and exist only inside the namespaces created here: nothing is routed out of
them and the host's own interfaces are untouched. Every name carries PREFIX and the creating process's pid
(`ffmh<pid>-a`), so `remove_stale()` can clear what a SIGKILLed earlier run left without touching a
concurrent one's. Removal kills every process inside a namespace first (a namespace with processes in it
outlives `ip netns del`), then deletes it (its veth ends go with it).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import time
from dataclasses import dataclass, field

PREFIX = "ffmh"
HOSTS = ("a", "b", "c")
# (left host, left address, right host, right address): one veth pair each, /24 per link.
LINKS = (("a", "10.213.1.1", "b", "10.213.1.2"), ("b", "10.213.2.2", "c", "10.213.2.3"))


class NetnsError(RuntimeError):
    pass


def ip(*args: str, check: bool = True, timeout: float = 10) -> subprocess.CompletedProcess:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=timeout)
    if check and done.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {done.stderr.strip() or done.returncode}")
    return done


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def list_namespaces() -> list[str]:
    out = ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def kill_inside(ns: str) -> int:
    """SIGKILLs every process in namespace `ns`; how many there were."""
    pids = [int(p) for p in ip("netns", "pids", ns, check=False).stdout.split() if p.isdigit()]
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    return len(pids)


def delete_namespace(ns: str) -> None:
    for _ in range(50):  # processes take a moment to die; then the namespace can go
        if not kill_inside(ns):
            break
        time.sleep(0.05)
    ip("netns", "del", ns, check=False)


def remove_stale() -> list[str]:
    """Namespaces of earlier runs whose creating process is gone (a SIGKILLed harness cannot clean up)."""
    removed = []
    for ns in list_namespaces():
        m = re.fullmatch(rf"{PREFIX}(\d+)-[a-z]", ns)
        if m and not _pid_alive(int(m.group(1))):
            delete_namespace(ns)
            removed.append(ns)
    return removed


def probe() -> str | None:
    """None when this process may create namespaces; else why not (one line)."""
    if os.geteuid() != 0:
        return "not root (network namespaces need CAP_SYS_ADMIN)"
    name = f"{PREFIX}{os.getpid()}-probe"
    try:
        ip("netns", "add", name)
        ip("netns", "exec", name, "ip", "link", "set", "lo", "up")
    except (NetnsError, FileNotFoundError, subprocess.TimeoutExpired) as e:
        return f"ip netns does not work here ({e})"
    finally:
        ip("netns", "del", name, check=False)
    return None


@dataclass
class Topology:
    """The three namespaces and two links; `create()`, then `remove()` (idempotent, never raises)."""

    tag: str = field(default_factory=lambda: str(os.getpid()))
    created: list[str] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"{PREFIX}{self.tag}-{host}"

    def veth(self, left: str, right: str, side: str) -> str:
        return f"{PREFIX}{self.tag[-5:]}{left}{right}{side}"[:15]  # interface names: at most 15 characters

    def address(self, host: str, peer: str) -> str:
        """`host`'s address on its link to `peer`."""
        for left, la, right, ra in LINKS:
            if (left, right) == (host, peer):
                return la
            if (right, left) == (host, peer):
                return ra
        raise KeyError(f"no link {host}-{peer}")

    def create(self) -> None:
        for host in HOSTS:
            ip("netns", "add", self.ns(host))
            self.created.append(self.ns(host))
            ip("netns", "exec", self.ns(host), "ip", "link", "set", "lo", "up")
        for left, la, right, ra in LINKS:
            lv, rv = self.veth(left, right, "l"), self.veth(left, right, "r")
            # Created inside the left namespace, so no interface ever appears in the host's own namespace.
            ip("-n", self.ns(left), "link", "add", lv, "type", "veth", "peer", "name", rv, "netns", self.ns(right))
            for host, dev, addr in ((left, lv, la), (right, rv, ra)):
                ip("-n", self.ns(host), "addr", "add", f"{addr}/24", "dev", dev)
                ip("-n", self.ns(host), "link", "set", dev, "up")

    def set_link(self, left: str, right: str, up: bool) -> None:
        """Both ends of the left-right link down (a partition: no RST, no FIN, packets vanish) or up."""
        state = "up" if up else "down"
        ip("-n", self.ns(left), "link", "set", self.veth(left, right, "l"), state)
        ip("-n", self.ns(right), "link", "set", self.veth(left, right, "r"), state)

    def exec_prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host)]

    def remove(self) -> list[str]:
        removed = []
        for ns in reversed(self.created):
            try:
                delete_namespace(ns)
                removed.append(ns)
            except Exception:  # noqa: BLE001 - cleanup goes on with the others
                pass
        self.created.clear()
        return removed
