"""compose.yaml, without a Docker engine: validated against the Compose Specification (with the loopback override
the real-engine test runs it with, tests/compose_real), and every command line in it run locally, with
tcp/router:7447 mapped to a loopback router (compose's own router command, through the zenohd stand-in), the
volumes to temp folders and the bus credentials from compose's own `secrets` command: each service must come up
(its liveliness token appears) and stop cleanly. `make compose-test` runs the file on a real engine."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import jsonschema
import pytest
import yaml
from compose_real.override import Ports, dump_yaml, host_network_override, load_yaml
from netutil import free_port
from synthetic import centred_at, make_capture

from facefind_common.core.grid import ptz_grid
from facefind_common.envs.capture import CaptureSpec
from facefind_common.envs.dataset import params_hash
from facefind_common.transport import bus
from facefind_common.utils.procs import Child, stop_all

ROOT = Path(__file__).resolve().parent.parent
SCHEMA = ROOT.parent / "shared" / "compose-spec.json"
COMPOSE_FILES = [ROOT / "compose.yaml", ROOT / "compose.camera.yaml"]
ZENOHD_STANDIN = ROOT / "docker" / "router-standin" / "zenohd"
BUS_SERVICES = ("learner", "actor", "actor-sim", "evaluator", "recorder", "bridge")  # they log in to the router


def load(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def defaults(text: str) -> str:
    """Compose's `${VAR:-default}` interpolation with nothing set: every variable takes its default."""
    return re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", text)


def validate(doc: dict) -> None:
    if not SCHEMA.exists():
        pytest.skip(f"{SCHEMA} not found (the shared folder beside the project)")
    jsonschema.Draft7Validator(json.loads(SCHEMA.read_text())).validate(doc)


@pytest.mark.parametrize("path", COMPOSE_FILES, ids=lambda p: p.name)
def test_compose_files_follow_the_compose_spec(path):
    validate(load(path))


def test_the_loopback_override_follows_the_spec_and_keeps_everything_on_loopback():
    compose = load(ROOT / "compose.yaml")
    override = load_yaml(dump_yaml(host_network_override(compose, Ports(7001, 7002, 7003, 7004, 7005, 7006))))
    validate(override)
    names = set(compose["services"])
    assert set(override["services"]) == names
    for name, s in override["services"].items():
        assert s["network_mode"] == "host", name
        assert set(s["extra_hosts"]) == {f"{n}:127.0.0.1" for n in names}, name
        text = " ".join(s.get("command", []) + s.get("healthcheck", {}).get("test", []))
        assert "0.0.0.0" not in text and ":7447" not in text and ":8080" not in text and ":52381" not in text, name
        if "ports" in compose["services"][name]:
            assert s["ports"] == [], name  # `!reset []`: host networking publishes nothing
    assert "--listen tcp/127.0.0.1:7001" in " ".join(override["services"]["router"]["command"])
    assert "--http-port 7005" in " ".join(override["services"]["camera-emulator"]["command"])
    if "liveview" in names:
        assert override["services"]["liveview"]["command"][-2:] == ["--port", "7006"]


def test_compose_uses_the_official_router_and_one_facefind_image():
    services = load(ROOT / "compose.yaml")["services"]
    # The router's default tag is the eclipse-zenoh release the services speak (a variable overrides it).
    assert services["router"]["image"] == "${FACEFIND_ZENOH_IMAGE:-eclipse/zenoh:" + version("eclipse-zenoh") + "}"
    images = {s.get("image") for name, s in services.items() if name != "router"}
    assert images == {"facefind:latest"}
    for name, s in services.items():
        cmd = " ".join(s.get("command", []))
        if name in BUS_SERVICES:
            assert "tcp/router:7447" in cmd, name
        assert s.get("restart") in ("unless-stopped", "always", "on-failure", "no"), name


def test_router_is_published_on_loopback_unless_asked():
    [port] = load(ROOT / "compose.yaml")["services"]["router"]["ports"]
    assert port.startswith("${FACEFIND_ROUTER_BIND:-127.0.0.1}:") and defaults(port) == "127.0.0.1:7447:7447"


def test_rendering_services_yield_the_cpu_as_up_nices_them():
    """The services `facefind up` starts niced get a low CPU weight in Compose; the learner keeps the default."""
    from facefind_common.ops.up import UpConfig, background_services

    services = load(ROOT / "compose.yaml")["services"]
    assert background_services(UpConfig(rig="ptz", env="mixed", actors=2)) == {"actor-1", "camera-emulator", "bridge"}
    for name in ("actor-sim", "camera-emulator", "bridge"):  # compose's names for those three
        assert services[name]["cpu_shares"] < 1024, name
    for name in ("learner", "actor", "evaluator", "router"):
        assert "cpu_shares" not in services[name], name


def test_learner_checkpoints_into_the_runs_volume():
    learner = load(ROOT / "compose.yaml")["services"]["learner"]
    command = learner["command"]
    run_dir = command[command.index("--run-dir") + 1]
    assert run_dir.startswith("/runs/") and "runs:/runs" in learner["volumes"]  # survives a restart: resumes
    assert learner["restart"] == "unless-stopped"


def test_every_bus_service_logs_in_with_the_secrets_volume():
    compose = load(ROOT / "compose.yaml")
    services = compose["services"]
    assert "secrets" in compose["volumes"]
    assert services["secrets"]["command"] == ["facefind", "secrets", "init", "/secrets"]
    assert services["secrets"]["restart"] == "no" and services["secrets"]["volumes"] == ["secrets:/secrets"]
    router = services["router"]
    assert router["command"][-2:] == ["-c", "/secrets/router.json5"]
    assert "secrets:/secrets:ro" in router["volumes"]
    assert router["depends_on"]["secrets"]["condition"] == "service_completed_successfully"
    camera = load(ROOT / "compose.camera.yaml")["services"]["bridge-camera"]
    for name, s in [*((n, services[n]) for n in BUS_SERVICES), ("bridge-camera", camera)]:
        assert "secrets:/secrets:ro" in s["volumes"], name
        assert s["environment"]["FACEFIND_SECRETS"] == "/secrets", name
        assert s["depends_on"]["secrets"]["condition"] == "service_completed_successfully", name



def local_argv(command: list[str], endpoint: str, tmp: Path, capture: Path) -> list[str]:
    """A compose command as a local command line: loopback router, temp volumes, this interpreter."""
    out = []
    for arg in command:
        arg = defaults(arg)
        arg = arg.replace("tcp/router:7447", endpoint).replace("tcp/0.0.0.0:7447", endpoint)
        arg = arg.replace("camera-emulator:", "127.0.0.1:")
        arg = "127.0.0.1" if arg == "0.0.0.0" else arg
        arg = arg.replace("/data/ptz-p0.mcap", str(capture)).replace("/runs/", f"{tmp}/runs/")
        arg = re.sub(r"^/secrets", str(tmp / "secrets"), arg)
        out.append(arg)
    if out[0] == "facefind":
        out = [sys.executable, "-m", "facefind_common.cli", *out[1:]]
    elif out[0] == "python":
        out[0] = sys.executable
    return out


EXPECTED_COMPONENT = {"learner": "learner", "actor": "auto", "actor-sim": "actor-sim", "evaluator": "evaluator",
                      "recorder": "recorder", "camera-emulator": None, "bridge": "bridge", "liveview": None}


@pytest.mark.timeout(240)
def test_every_compose_command_runs_locally(tmp_path, monkeypatch):
    services = load(ROOT / "compose.yaml")["services"]
    assert set(services) == {"secrets", "router", "capture", *EXPECTED_COMPONENT}  # every service is run here
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    children: list[Child] = []
    # The one-shot secrets service, then everything (this test's own session too) logs in with its output.
    secrets = subprocess.run(local_argv(services["secrets"]["command"], endpoint, tmp_path, tmp_path),
                             capture_output=True, text=True, timeout=60)
    assert secrets.returncode == 0 and (tmp_path / "secrets" / "router.json5").is_file(), secrets.stderr
    monkeypatch.setenv("FACEFIND_SECRETS", str(tmp_path / "secrets"))
    try:
        # Compose's router command line, run by the zenohd stand-in the real-engine test's router image uses.
        router = [sys.executable, str(ZENOHD_STANDIN), *local_argv(services["router"]["command"], endpoint,
                                                                   tmp_path, tmp_path)]
        children.append(Child("router", router, tmp_path / "router.log"))
        # The one-shot capture service. Rendering the full ptz grid takes minutes, so a synthetic capture
        # stamped with the same parameters is put where the command writes: the command must re-use it.
        capture = tmp_path / "ptz-p0.mcap"
        spec = CaptureSpec(rig="ptz", persons=(0,))
        make_capture(capture, ptz_grid(), centred_at((13, 20), scale=0.05),
                     meta_extra={"params_hash": params_hash(spec.params())})
        cap = local_argv(services["capture"]["command"], endpoint, tmp_path, capture)
        done = subprocess.run(cap, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0 and "capture:" in done.stdout, done.stdout + done.stderr
        small_ptz_capture = capture
        with bus.open_session("client", connect=[endpoint], connect_timeout_s=20, role="operator") as session:
            members = bus.Membership(session, "ptz")
            # The emulator's fixed ports become free ones, in its flags and in the bridge's URLs.
            ports = {"--serial-port": free_port(), "--tcp-port": free_port(), "--udp-port": free_port(),
                     "--http-port": free_port()}
            for name in EXPECTED_COMPONENT:
                argv = local_argv(services[name]["command"], endpoint, tmp_path, small_ptz_capture)
                if name == "camera-emulator":
                    argv += [str(x) for kv in ports.items() for x in kv]
                elif name == "liveview":
                    argv += ["--port", str(free_port())]
                argv = [a.replace(":52381", f":{ports['--udp-port']}").replace(":8080/", f":{ports['--http-port']}/")
                        for a in argv]
                children.append(Child(name, argv, tmp_path / f"{name}.log"))
            want = {c for c in EXPECTED_COMPONENT.values() if c not in ("auto", None)}
            ok = members.wait_until(lambda live: want <= live and any(c.startswith("actor-") and c != "actor-sim"
                                                                     for c in live), 180)
            assert ok, (members.live, {c.name: c.tail(5) for c in children})
            members.close()
        for c in children[1:]:
            assert c.alive, (c.name, c.tail())
    finally:
        stop_all(children[1:], timeout=20)
        stop_all(children[:1], timeout=5)
    for c in children[1:]:
        assert c.proc.returncode == 0, (c.name, c.tail())
