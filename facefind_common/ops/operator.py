"""Operator commands (`facefind status`, `alive`, `find --connect`) find their bus credentials by themselves.

Where they look, first match wins:

1. `$FACEFIND_SECRETS` (what services use; set it to connect to another machine's system);
2. the run folder of a `facefind up` whose router is running on the endpoint's port: `runs/<time>/secrets`
   (runs/ under the current folder, where `facefind up` writes it; up.json says the port, children.json the
   router's pid);
3. the Compose project's `secrets` volume (`facefind_secrets`, or `<COMPOSE_PROJECT_NAME>_secrets`), when this
   user can read it;
4. the newest `runs/<time>/secrets`.

A session that cannot be opened gets one line that says why, never a bare "Timeout!": nothing listens at the
endpoint, or the router answers but refused the session (no credentials found: which variable to set; the
wrong ones: which folder they came from).
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from facefind_common.transport import auth, bus

COMPOSE_PROJECT = "facefind"  # compose.yaml's `name:`
RUNS = Path("runs")  # where `facefind up` puts its run folders (relative to where it was started)


class ConnectProblem(RuntimeError):
    """The session could not be opened; str() is the one line to show."""


@dataclass(frozen=True)
class Credentials:
    folder: Path
    source: str  # where they came from, for messages: "FACEFIND_SECRETS", "facefind up run runs/...", ...


def endpoint_address(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a tcp/ or tls/ endpoint ("tcp/127.0.0.1:7447", "tls/[::1]:7447"), else None."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls") or ":" not in rest:
        return None
    host, _, port = rest.split("#")[0].rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def _pid_alive(pid: object) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    return True


def _run_router_port(run: Path) -> int | None:
    """The port of the router `facefind up` started for this run, when that router is still running."""
    try:
        up = json.loads((run / "up.json").read_text())
        children = json.loads((run / "children.json").read_text())
        port = int(up["config"]["port"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    router = children.get("router") if isinstance(children, dict) else None
    return port if isinstance(router, dict) and _pid_alive(router.get("pid")) else None


def run_secrets(runs: Path = RUNS) -> list[Path]:
    """runs/*/secrets folders that hold an operator identity, newest first."""
    try:
        found = [p for p in runs.glob("*/secrets") if (p / "operator.json").is_file()]
    except OSError:
        return []
    return sorted(found, key=lambda p: (p / "operator.json").stat().st_mtime, reverse=True)


def compose_volumes() -> list[Path]:
    """Where Docker keeps the Compose project's secrets volume (rootful, then rootless)."""
    name = f"{os.environ.get('COMPOSE_PROJECT_NAME') or COMPOSE_PROJECT}_secrets"
    data_home = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return [Path("/var/lib/docker/volumes") / name / "_data", data_home / "docker" / "volumes" / name / "_data"]


def _readable(folder: Path, role: str) -> bool:
    try:
        return os.access(folder / f"{role}.json", os.R_OK) and (folder / f"{role}.json").is_file()
    except OSError:
        return False


def find_credentials(endpoint: str, role: str = "operator", *, runs: Path = RUNS,
                     volumes: list[Path] | None = None) -> Credentials | None:
    """The secrets folder for an operator session to `endpoint` (see the module doc), or None."""
    explicit = auth.secrets_dir()
    if explicit is not None:
        return Credentials(explicit, auth.ENV)
    address = endpoint_address(endpoint)
    candidates = run_secrets(runs)
    for folder in candidates:
        port = _run_router_port(folder.parent)
        if address is not None and port == address[1] and _readable(folder, role):
            return Credentials(folder, f"the running facefind up in {folder.parent}")
    for folder in compose_volumes() if volumes is None else volumes:
        if _readable(folder, role):
            return Credentials(folder, f"the Compose secrets volume {folder}")
    for folder in candidates:
        if _readable(folder, role):
            return Credentials(folder, f"the newest run {folder.parent}")
    return None


def _listening(address: tuple[str, int], timeout: float = 2.0) -> bool:
    try:
        with socket.create_connection(address, timeout=timeout):
            return True
    except OSError:
        return False


def _hint() -> str:
    unreadable = [v for v in compose_volumes() if (v.parent.is_dir() and not os.access(v, os.R_OK))]
    compose = (f"; the Compose secrets volume {unreadable[0]} is root's: run as root or "
               "`docker compose exec learner facefind ...`" if unreadable else "")
    return (f"set {auth.ENV} to the folder with operator.json (facefind up: RUN/secrets; Compose: the secrets "
            f"volume; facefind secrets init DIR){compose}")


def open_operator_session(endpoint: str, role: str = "operator", *,
                          connect_timeout_s: float = bus.CONNECT_TIMEOUT_S, runs: Path = RUNS):
    """A client session to `endpoint` as `role`, with the credentials find_credentials finds (none: the
    router may take anyone, e.g. `facefind up --no-auth`). ConnectProblem with one line when it fails."""
    import zenoh

    address = endpoint_address(endpoint)
    if address is not None and not _listening(address):
        raise ConnectProblem(f"cannot reach the router at {endpoint}: nothing listens there (start the system: "
                             "facefind up, or docker compose up)")
    creds = find_credentials(endpoint, role, runs=runs)
    try:
        extra = auth.client_settings(role, creds.folder) if creds else {}
    except auth.SecretsError as e:
        raise ConnectProblem(f"credentials from {creds.source}: {e}") from None
    try:
        return bus.open_session("client", connect=[endpoint], extra=extra, connect_timeout_s=connect_timeout_s)
    except zenoh.ZError as e:
        if creds is None:
            raise ConnectProblem(f"the router at {endpoint} refused the session (it needs credentials and none "
                                 f"were found): {_hint()}") from None
        if address is not None:
            raise ConnectProblem(f"the router at {endpoint} refused the {role} credentials from {creds.source} "
                                 f"({creds.folder}): set {auth.ENV} to the secrets folder of the system at "
                                 f"{endpoint}") from None
        raise ConnectProblem(f"cannot reach the router at {endpoint} (credentials from {creds.source}): "
                             f"{e}") from None
