"""compose.yaml cannot run here (no Docker engine), so it is validated against the Compose Specification
and every facefind command line in it is run locally, with tcp/router:7447 mapped to a loopback router and
the volumes to temp folders: each service must come up (its liveliness token appears) and stop cleanly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import yaml
from netutil import free_port
from synthetic import centred_at, make_capture

from facefind_common import bus
from facefind_common.capture import CaptureSpec
from facefind_common.dataset import params_hash
from facefind_common.grid import ptz_grid
from facefind_common.procs import Child, stop_all

ROOT = Path(__file__).resolve().parent.parent
SCHEMA = ROOT.parent / "shared" / "compose-spec.json"
COMPOSE_FILES = [ROOT / "compose.yaml", ROOT / "compose.camera.yaml"]


def load(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


@pytest.mark.parametrize("path", COMPOSE_FILES, ids=lambda p: p.name)
def test_compose_files_follow_the_compose_spec(path):
    if not SCHEMA.exists():
        pytest.skip(f"{SCHEMA} not found (the shared folder beside the project)")
    jsonschema.Draft7Validator(json.loads(SCHEMA.read_text())).validate(load(path))


def test_compose_uses_the_official_router_and_one_facefind_image():
    services = load(ROOT / "compose.yaml")["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh")
    images = {s.get("image") for name, s in services.items() if name != "router"}
    assert images == {"facefind:latest"}
    for name, s in services.items():
        cmd = " ".join(s.get("command", []))
        if name not in ("router", "capture", "camera-emulator"):
            assert "tcp/router:7447" in cmd, name
        assert s.get("restart") in ("unless-stopped", "always", "on-failure", "no"), name



def local_argv(command: list[str], endpoint: str, tmp: Path, capture: Path) -> list[str]:
    """A compose command as a local command line: loopback router, temp volumes, this interpreter."""
    out = []
    for arg in command:
        arg = arg.replace("tcp/router:7447", endpoint).replace("camera-emulator:", "127.0.0.1:")
        arg = "127.0.0.1" if arg == "0.0.0.0" else arg
        arg = arg.replace("/data/ptz-p0.mcap", str(capture)).replace("/runs/", f"{tmp}/runs/")
        out.append(arg)
    if out[0] == "facefind":
        out = [sys.executable, "-m", "facefind_common.cli", *out[1:]]
    elif out[0] == "python":
        out[0] = sys.executable
    return out


EXPECTED_COMPONENT = {"learner": "learner", "actor": "auto", "actor-sim": "actor-sim", "evaluator": "evaluator",
                      "recorder": "recorder", "camera-emulator": None, "bridge": "bridge"}


@pytest.mark.timeout(240)
def test_every_compose_command_runs_locally(tmp_path):
    services = load(ROOT / "compose.yaml")["services"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    children: list[Child] = []
    try:
        children.append(Child("router", [sys.executable, "-m", "facefind_common.bus", "router", "--listen", endpoint],
                              tmp_path / "router.log"))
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
        with bus.open_session("client", connect=[endpoint], connect_timeout_s=20) as session:
            members = bus.Membership(session, "ptz")
            # The emulator's fixed ports become free ones, in its flags and in the bridge's URLs.
            ports = {"--serial-port": free_port(), "--tcp-port": free_port(), "--udp-port": free_port(),
                     "--http-port": free_port()}
            for name in EXPECTED_COMPONENT:
                argv = local_argv(services[name]["command"], endpoint, tmp_path, small_ptz_capture)
                if name == "camera-emulator":
                    argv += [str(x) for kv in ports.items() for x in kv]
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
