"""`facefind find` as a camera user runs it, and operator commands that find their credentials by themselves.

- `find --emulator` with the shipped weights centres the face on the emulated camera and saves the episode;
- its bad inputs (a URL, a camera that does not answer, weights that do not load, a start outside the soft
  limits) are one line on stderr and exit status 2, before anything moves;
- `find --connect` asks a bridge in find mode through an authenticated router, as the operator;
- `facefind status` with no FACEFIND_SECRETS reads a running `facefind up` (its RUN/secrets), and against an
  authenticated router with no credentials anywhere says in one line which variable to set.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from netutil import free_port, wait_until

from facefind_common import cli
from facefind_common.ops import operator
from facefind_common.transport import auth, bus

REPO = Path(__file__).resolve().parents[1]
STEP_LINE = re.compile(r"^step +\d+ ", re.M)


@pytest.fixture
def no_credentials(monkeypatch, tmp_path):
    """No FACEFIND_SECRETS, no runs/ in the current folder, no Compose volume: nothing to find."""
    monkeypatch.delenv(auth.ENV, raising=False)
    monkeypatch.setattr(operator, "compose_volumes", lambda: [])
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.chdir(empty)


def one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.timeout(240)
def test_find_on_the_emulator_with_the_shipped_weights_centres_the_face_and_saves_the_episode(tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "episode.gif"
    rc = cli.main(["find", "--emulator", "--weights", "pretrained:ptz", "--save", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "start " in printed and "found: the face is centred" in printed, printed
    lines = [line for line in printed.splitlines() if STEP_LINE.match(line)]
    steps = len(lines)
    assert 1 <= steps <= 20  # the emulator's start is off the face: the policy moves the camera
    assert all(("ratio" in line or "no face" in line) and "reward" in line for line in lines), printed
    with Image.open(out) as gif:
        assert gif.n_frames == steps + 1  # the start and one frame per step, with box and circle drawn


def test_bad_inputs_are_one_line_and_exit_2_before_anything_moves(tmp_path, capsys):
    from facefind_common.camera.emulator import CameraEmulator, EmulatorConfig

    garbage = tmp_path / "weights.safetensors"
    garbage.write_bytes(b"not a checkpoint" * 8)
    closed = free_port()
    cases = [
        (["--camera", "ftp://192.0.2.1", "--video", "0"], "argument --camera"),
        (["--camera", f"visca-tcp://127.0.0.1:{closed}", "--video", "0"], "does not answer"),
        (["--camera", f"visca-udp://127.0.0.1:{closed}", "--video", "0"], "does not answer"),
        (["--camera", "/dev/ttyUSB-none", "--video", "0"], "does not answer"),
        (["--emulator", "--weights", str(garbage)], "argument --weights"),
        (["--emulator", "--weights", "pretrained:nope"], "argument --weights"),
        (["--camera", "visca-udp://127.0.0.1"], "argument --video"),
        (["--connect", f"tcp/127.0.0.1:{closed}"], "nothing listens"),
        (["--connect", f"tcp/127.0.0.1:{closed}", "--weights", "pretrained:ptz"], "argument --weights"),
        (["--photo", str(garbage)], "argument --photo"),
    ]
    with CameraEmulator(EmulatorConfig(serial_port=None, tcp_port=None, udp_port=0, http_port=0,
                                       time_scale=0.0)) as emu:
        urls = emu.urls
        cases.append((["--camera", urls["udp"], "--video", urls["mjpeg"], "--start", "45,0"], "soft limits"))
        for argv, why in cases:
            rc = cli.main(["find", *argv])
            err = capsys.readouterr().err
            line = one_error_line(err)
            assert rc == 2 and line.startswith("facefind find: error:") and why in line, (argv, err)
        assert emu.pose_units() == (0, 0)  # the start outside the limits sent nothing
    for argv in (["--emulator", "--save", "ep.jpg"], ["--emulator", "--max-steps", "0"], []):
        with pytest.raises(SystemExit) as exit_:
            cli.main(["find", *argv])
        assert exit_.value.code == 2
        assert one_error_line(capsys.readouterr().err)


@pytest.mark.timeout(120)
def test_ctrl_c_ends_the_episode_and_stops_the_camera():
    """A user presses Ctrl-C while the camera moves: the episode ends after that move, the camera gets a
    pan-tilt Stop, and the outcome is 'not found' (exit 1)."""
    import select
    import signal

    from facefind_common.camera.emulator import CameraEmulator, EmulatorConfig

    with CameraEmulator(EmulatorConfig(serial_port=None, tcp_port=None, udp_port=0, http_port=0,
                                       time_scale=2.0)) as emu:  # slow moves: the signal comes during one
        proc = subprocess.Popen([sys.executable, "-m", "facefind_common.cli", "find", "--camera", emu.urls["udp"],
                                 "--video", emu.urls["mjpeg"], "--start", "0,0", "--max-steps", "1000"],
                                cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        try:
            out, deadline = "", time.monotonic() + 90
            while "\nstart " not in out and time.monotonic() < deadline and proc.poll() is None:
                if select.select([proc.stdout], [], [], 1.0)[0]:
                    out += proc.stdout.readline()
            assert "\nstart " in out, out
            proc.send_signal(signal.SIGINT)
            rest, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        out += rest
        assert proc.returncode == 1 and "not found: stopped (Ctrl-C)" in out, out
        assert emu.counters["Drive"] >= 1  # the pan-tilt Stop


def test_credentials_come_from_the_variable_then_the_running_up_then_compose_then_the_newest_run(
        tmp_path, monkeypatch):
    monkeypatch.delenv(auth.ENV, raising=False)
    runs = tmp_path / "runs"
    for name, port, pid in (("20260101-000000", 7447, os.getpid()), ("20260102-000000", 9999, None)):
        auth.init_secrets(runs / name / "secrets")
        (runs / name / "up.json").write_text(json.dumps({"config": {"port": str(port)}}))
        (runs / name / "children.json").write_text(json.dumps({"router": {"pid": pid, "alive": pid is not None}}))
        time.sleep(0.02)  # distinct mtimes: the second run is the newer one
    volume = tmp_path / "volume"
    auth.init_secrets(volume)
    found = operator.find_credentials("tcp/127.0.0.1:7447", runs=runs, volumes=[volume])
    assert found.folder == runs / "20260101-000000" / "secrets" and "running facefind up" in found.source
    found = operator.find_credentials("tcp/127.0.0.1:7448", runs=runs, volumes=[volume])
    assert found.folder == volume and "Compose" in found.source
    found = operator.find_credentials("tcp/127.0.0.1:7448", runs=runs, volumes=[])
    assert found.folder == runs / "20260102-000000" / "secrets" and "newest run" in found.source
    monkeypatch.setenv(auth.ENV, str(volume))
    assert operator.find_credentials("tcp/127.0.0.1:7447", runs=runs).source == auth.ENV
    assert operator.find_credentials("tcp/127.0.0.1:7447", runs=tmp_path / "none", volumes=[]).folder == volume
    monkeypatch.delenv(auth.ENV)
    assert operator.find_credentials("tcp/127.0.0.1:7447", runs=tmp_path / "none", volumes=[]) is None


@pytest.fixture
def auth_router(tmp_path):
    """An authenticated router (secrets init's router.json5) in this process; (endpoint, secrets folder)."""
    folder = tmp_path / "secrets"
    auth.init_secrets(folder)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint], config_file=str(folder / "router.json5")):
        yield endpoint, folder


@pytest.mark.timeout(60)
def test_status_without_credentials_says_which_variable_to_set_not_timeout(auth_router, no_credentials, capsys):
    endpoint, _ = auth_router
    rc = cli.main(["status", "--once", "--connect", endpoint])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 1 and f"set {auth.ENV}" in line and "Timeout" not in line, line
    rc = cli.main(["find", "--connect", endpoint])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and f"set {auth.ENV}" in line and "needs credentials" in line, line


def test_up_on_a_taken_port_says_so_at_once(tmp_path, capsys):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        rc = cli.main(["up", "--port", str(port), "--run-dir", str(tmp_path / "run")])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and f"port {port} is taken" in line and "--port" in line, line
    assert not (tmp_path / "run").exists()  # nothing started, nothing rendered


@pytest.mark.timeout(240)
def test_status_with_no_variable_reads_a_running_up(tmp_path, small_ptz_capture):
    """A user starts `facefind up` and, in another terminal in the same folder, `facefind status`."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k != auth.ENV}
    up = subprocess.Popen([sys.executable, "-m", "facefind_common.cli", "up", "--rig", "ptz", "--env", "replay",
                           "--actors", "1", "--dataset", str(small_ptz_capture), "--port", str(port),
                           "--time-budget", "200", "--no-bridge", "--no-record", "--no-live-view",
                           "--set", "torch_threads=1"],
                          cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        def router_log() -> str:
            assert up.poll() is None, up.communicate()[0][-3000:]
            logs = list((tmp_path / "runs").glob("*/logs/router.log"))
            return logs[0].read_text() if logs else ""

        wait_until(lambda: "with auth" in router_log(), 120, "facefind up's authenticated router")
        status = subprocess.run([sys.executable, "-m", "facefind_common.cli", "status", "--once", "--json",
                                 "--connect", f"tcp/127.0.0.1:{port}", "--wait", "60"],
                                cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
        assert status.returncode == 0, status.stderr
        seen = json.loads(status.stdout)
        assert seen["live"] and set(seen["live"]) <= {"learner", "actor-0", "evaluator"}, seen
    finally:
        up.terminate()
        try:
            up.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            up.kill()
            up.communicate()


@pytest.mark.timeout(240)
def test_find_connect_asks_a_bridge_in_find_mode_through_an_authenticated_router(auth_router, tmp_path,
                                                                                 monkeypatch, capsys):
    endpoint, folder = auth_router
    env = {**os.environ, "PYTHONPATH": str(REPO), auth.ENV: str(folder)}
    emulator = subprocess.Popen([sys.executable, "-m", "services.camera_emulator", "--serial-port", "-1",
                                 "--tcp-port", "-1", "--udp-port", "0", "--http-port", "0", "--time-scale", "0.25"],
                                cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    bridge = None
    try:
        urls = json.loads(emulator.stdout.readline())
        bridge = subprocess.Popen([sys.executable, "-m", "services.ptz_bridge", "--mode", "find", "--weights",
                                   "pretrained:ptz", "--camera", urls["udp"], "--video", urls["mjpeg"],
                                   "--connect", endpoint, "--progress-every", "0"],
                                  cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        with bus.open_session("client", connect=[endpoint], extra=auth.client_settings("operator", folder)) as s:
            def bridge_alive() -> bool:
                assert bridge.poll() is None, bridge.communicate()[1][-2000:]
                return any(r.ok is not None for r in s.liveliness().get(bus.alive_key("ptz", "bridge"), timeout=1))
            wait_until(bridge_alive, 120, "the bridge's liveliness token")
        monkeypatch.setenv(auth.ENV, str(folder))
        save = tmp_path / "final.png"
        rc = cli.main(["find", "--connect", endpoint, "--save", str(save)])
        printed = capsys.readouterr().out
        assert rc == 0 and f"bridge at {endpoint}" in printed and "found: the face is centred" in printed, printed
        assert save.stat().st_size > 0
    finally:
        for proc in (bridge, emulator):
            if proc is not None:
                proc.terminate()
                proc.communicate(timeout=30)
