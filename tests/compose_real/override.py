"""The Compose override the real-engine test runs compose.yaml with: all traffic on loopback.

Every service gets host networking (`network_mode: host`) and `extra_hosts` mapping every service name to
127.0.0.1, so `tcp/router:7447` and `camera-emulator:8080` still resolve, to this machine. Because the host's
ports are shared with everyone on the machine, the fixed ports (router 7447, the emulator's 8080, 52381, ...)
(and the live view's 8765)
become free ones in the command lines and healthchecks, and listeners bind 127.0.0.1 instead of 0.0.0.0.
The published ports are reset (`ports: !reset []`): host networking publishes nothing. Optionally the
`data` volume (the capture) becomes an external one that `docker compose down -v` keeps: a capture cache.

Used by tests/compose_real/run.py (writes it next to its logs) and tests/test_compose.py (validates it).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROUTER_PORT = 7447


@dataclass(frozen=True)
class Ports:
    router: int
    serial: int
    tcp: int
    udp: int
    http: int
    liveview: int


def _rewrite(arg: str, ports: Ports) -> str:
    arg = arg.replace(f":{ROUTER_PORT}", f":{ports.router}")
    arg = arg.replace(":52381", f":{ports.udp}").replace(":8080/", f":{ports.http}/")
    arg = re.sub(r"\b0\.0\.0\.0\b", "127.0.0.1", arg)
    return arg


def host_network_override(compose: dict, ports: Ports, data_volume: str | None = None) -> dict:
    """The override for `compose` (compose.yaml, parsed): see the module doc. `data_volume`: an existing
    volume to use as the `data` volume (the capture cache, kept by `down -v`), else compose's own."""
    names = sorted(compose["services"])
    hosts = [f"{name}:127.0.0.1" for name in names]
    services: dict[str, dict] = {}
    for name, service in compose["services"].items():
        out: dict = {"network_mode": "host", "extra_hosts": hosts}
        command = service.get("command")
        if command:
            command = [_rewrite(a, ports) for a in command]
            if name == "camera-emulator":
                command += ["--serial-port", str(ports.serial), "--tcp-port", str(ports.tcp),
                            "--udp-port", str(ports.udp), "--http-port", str(ports.http)]
            elif name == "liveview":
                command += ["--port", str(ports.liveview)]
            out["command"] = command
        health = service.get("healthcheck")
        if health and isinstance(health.get("test"), list):
            out["healthcheck"] = {"test": [_rewrite(a, ports) for a in health["test"]]}
        if "ports" in service:
            out["ports"] = ResetList()
        if "networks" in service:  # Compose refuses network_mode: host beside networks
            out["networks"] = ResetList()
        services[name] = out
    override: dict = {"services": services}
    if data_volume:
        override["volumes"] = {"data": {"name": data_volume, "external": True}}
    return override


class ResetList(list):
    """An empty list that dump_yaml writes as `!reset []` (Compose's tag for "drop the base file's value")."""


def dump_yaml(override: dict) -> str:
    import yaml

    class Dumper(yaml.SafeDumper):
        pass

    Dumper.add_representer(ResetList, lambda d, v: d.represent_sequence("!reset", [], flow_style=True))
    return yaml.dump(override, Dumper=Dumper, sort_keys=False, width=120)


def load_yaml(text: str) -> dict:
    """Reads a compose file that may use `!reset` (yaml.safe_load refuses unknown tags)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_constructor("!reset", lambda loader, node: ResetList())
    return yaml.load(text, Loader=Loader)
