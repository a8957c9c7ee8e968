"""Attacks an allowed identity can make, each against the part that must hold (docs/security.md, attack table):
the status board and `facefind status` against crashing and spoofing Stats, the live view against a foreign
Origin, a missing token, a fake source name and a flood of ids, a taken live-view port, the recorder against
a 50 MB blob flood, a bad FACEFIND_SECRETS and `secrets init --host ''`, the emulator's fault endpoint."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from netutil import free_port, wait_for

from facefind_common import cli
from facefind_common.camera.emulator import CameraEmulator, EmulatorConfig, build_parser
from facefind_common.ops.status import StatusBoard
from facefind_common.ops.up import port_taken
from facefind_common.transport import auth, bus, wire

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", "FACEFIND_SECRETS": ""}
ANSI = "\x1b[2J\x1b]0;pwned\x07"  # clear the screen, retitle the terminal


@pytest.fixture
def endpoint():
    """An unauthenticated in-process router (the access control is test_auth's); its endpoint."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[ep]):
        yield ep


def client(ep: str, **kw):
    return bus.open_session("client", connect=[ep], **kw)


def stats(component: str, **values) -> bytes:
    return wire.Stats(component=component, values=values).encode()


def put_until(session, key: str, payload: bytes, done, timeout: float, what: str):
    """Publishes `payload` on `key` until `done()` (a subscriber may join late): bounded, no sleep-and-hope."""
    pub = bus.declare_publisher(session, key)
    try:
        return wait_for(lambda: pub.put(payload) or done(), timeout, what, step=0.05)
    finally:
        pub.undeclare()


# ------------------------------------------------------------------------------------------ status board

def test_board_survives_crashing_and_spoofing_stats(endpoint):
    with client(endpoint) as watcher, client(endpoint) as attacker:
        board = StatusBoard(watcher, "ptz")
        try:
            learner = bus.declare_publisher(attacker, bus.stats_key("ptz", "learner"))
            learner.put(stats("learner", updates=100, updates_per_s=15.0, replay_size=5000, loss=0.01))
            # the crashing Stats of the attack table, then a spoof of the learner's row with escapes
            key = bus.stats_key("ptz", "actor-0")
            put_until(attacker, key, stats("actor-0", weights_version="x", epsilon=ANSI, episodes=ANSI),
                      lambda: board.poll() or "actor-0" in board.latest and "learner" in board.latest, 10,
                      "the board took the crashing stats")
            text = board.render(11.0, {"learner": 0, "actor-0": 0})
            actor_row = next(line for line in text.splitlines() if line.startswith("actor-0"))
            assert "?" in actor_row  # the string where a number belongs is shown as "?", not formatted
            assert board.counts["bad_values"] > 0 and "\x1b" not in text
            put_until(attacker, key, stats("learner", updates=999_999, updates_per_s=31337.0, loss=ANSI),
                      lambda: board.poll() or board.counts["spoofed"] >= 1, 10, "the board took the spoof")
            text = board.render(12.0, {"learner": 0, "actor-0": 0})
            assert board.counts["render_errors"] == 0
            assert "\x1b" not in text and "\x07" not in text  # no escape sequence reaches the terminal
            assert "31337" not in text and "999999" not in text  # the learner's row keeps the learner's figures
            learner_row = next(line for line in text.splitlines() if line.startswith("learner"))
            assert " 15 u/s" in learner_row and "100" in learner_row
            snap = json.dumps(board.snapshot())
            assert "\\u001b" not in snap and "\x1b" not in snap
            assert board.snapshot()["components"]["learner"]["updates"] == 100  # rows by key in JSON too
        finally:
            board.close()


def test_a_render_error_is_counted_and_never_raises(endpoint):
    with client(endpoint) as s:
        board = StatusBoard(s, "ptz")
        try:
            board.latest["learner"] = {"updates": 1}
            board.members = None  # whatever breaks inside render
            line = board.render(1.0)
            assert board.counts["render_errors"] == 1 and "unavailable" in line and "\n" not in line
        finally:
            board.members = bus.Membership(s, "ptz")
            board.close()


def test_facefind_status_survives_the_crashing_and_spoofing_stats(endpoint, tmp_path):
    with client(endpoint) as attacker:
        token = bus.declare_alive(attacker, "ptz", "actor-0")
        pub = bus.declare_publisher(attacker, bus.stats_key("ptz", "actor-0"))
        procs = {fmt: subprocess.Popen([sys.executable, "-m", "facefind_common.cli", "status", "--once", "--wait",
                                        "4", "--connect", endpoint, *(["--json"] if fmt == "json" else [])],
                                       cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True)
                 for fmt in ("text", "json")}
        try:
            deadline = time.monotonic() + 60
            while any(p.poll() is None for p in procs.values()) and time.monotonic() < deadline:
                pub.put(stats("actor-0", weights_version="x"))
                pub.put(stats("learner", updates=31337, loss=ANSI))
                time.sleep(0.05)
            out = {fmt: p.communicate(timeout=30) for fmt, p in procs.items()}
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
            token.undeclare()
    for fmt, p in procs.items():
        stdout, stderr = out[fmt]
        assert p.returncode == 0, (fmt, stderr)
        assert "Traceback" not in stderr and "\x1b" not in stdout and "actor-0" in stdout, (fmt, stdout)
        if fmt == "json":  # the spoof is filed under the key it came on, never as the learner
            assert "learner" not in json.loads(stdout)["components"], stdout
        else:
            assert "31337" not in stdout, stdout


# ------------------------------------------------------------------------------------------------ live view

def upgrade(port: int, origin: str | None = None, path: str = "/", timeout: float = 10.0) -> str:
    """The status line of the live view's answer to a WebSocket upgrade request."""
    lines = [f"GET {path} HTTP/1.1", f"Host: 127.0.0.1:{port}", "Upgrade: websocket", "Connection: Upgrade",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13",
             "Sec-WebSocket-Protocol: foxglove.sdk.v1"]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        data = b""
        while b"\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
    return data.split(b"\r\n", 1)[0].decode()


@pytest.fixture
def view_factory(endpoint):
    from services.liveview.liveview import LiveView, LiveViewConfig

    views, sessions = [], []

    def make(**kw):
        session = client(endpoint)
        sessions.append(session)
        view = LiveView(LiveViewConfig(connect=(endpoint,), port=0, q_values=False, progress_every_s=0, **kw),
                        session)
        views.append(view)
        return view

    yield make
    for v in views:
        v.close()
    for s in sessions:
        s.close()


def test_live_view_refuses_a_foreign_origin_and_admits_local_pages(view_factory):
    view = view_factory()
    assert " 403 " in upgrade(view.port, "https://evil.example")
    assert " 403 " in upgrade(view.port, "null")  # a sandboxed frame hides its origin
    assert " 101 " in upgrade(view.port, "http://localhost:5173")  # Foxglove served from this machine
    assert " 101 " in upgrade(view.port, "http://127.0.0.1:8000")
    assert " 101 " in upgrade(view.port, None)  # a program, not a web page
    assert view.front.forbidden == 2
    more = view_factory(allow_origins=("https://app.foxglove.dev",))
    assert " 101 " in upgrade(more.port, "https://app.foxglove.dev")
    assert " 403 " in upgrade(more.port, "https://app.foxglove.dev.evil.example")


def test_live_view_token_is_required_when_set(view_factory):
    view = view_factory(token="s3cret-token")
    assert " 403 " in upgrade(view.port, "http://localhost")
    assert " 403 " in upgrade(view.port, "http://localhost", path="/?token=wrong")
    assert " 101 " in upgrade(view.port, "http://localhost", path="/?token=s3cret-token")


def segment(actor: str, n: int = 3) -> bytes:
    rng = np.random.default_rng(0)
    return wire.Transitions(
        rig="ptz", actor=actor, episode=1, frames=rng.integers(0, 255, (n + 1, 84, 84), np.uint8),
        actions=np.ones(n, np.uint8), rewards=np.full(n, -0.05, np.float32), terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool), weights_version=np.zeros(n, np.int64)).encode()


def test_live_view_names_sources_by_key_bounds_and_forgets_them(view_factory, endpoint):
    view = view_factory(idle_s=5.0, max_sources=3)
    with client(endpoint) as attacker:
        fake = segment("bridge")  # an actor advertising the bridge's camera stream
        put_until(attacker, bus.transitions_key("ptz", "actor-evil"), fake,
                  lambda: view.poll() or "actor-evil" in view.pacer.playing, 10, "the view took the segment")
        assert "bridge" not in view.pacer.playing
        view.poll(time.monotonic() + 1.0)
        assert any("actor-evil" in t for t in view.channels)  # its channels exist while it is shown
        for i in range(6):  # a flood of ids: at most max_sources are held
            put_until(attacker, bus.transitions_key("ptz", f"actor-{i}"), segment(f"actor-{i}"),
                      lambda: view.poll() or view.transitions.qsize() == 0, 10, "the view drained")
        wait_for(lambda: view.poll() or len(view._seen) + view.too_many_sources >= 7 and view.transitions.qsize() == 0,
                 10, "every segment taken")
        assert len(view.pacer.playing) <= 3 and view.too_many_sources >= 4
        view.poll(time.monotonic() + 60.0)  # all idle now
        assert not view.pacer.playing and view.evicted >= 3
        assert not [t for t in view.channels if "/transitions/" in t]


def test_a_taken_live_view_port_is_one_line_with_the_real_port():
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        taken = holder.getsockname()[1]
        assert port_taken(taken) and not port_taken(free_port())
        router = f"tcp/127.0.0.1:{free_port()}"
        with bus.open_session("router", listen=[router]):
            view = subprocess.Popen([sys.executable, "-m", "services.liveview", "--connect", router, "--port",
                                     str(taken), "--no-q-values", "--progress-every", "0"], cwd=REPO, env=ENV,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            try:
                lines = []
                deadline = time.monotonic() + 90
                while not any("ws://" in line for line in lines) and time.monotonic() < deadline:
                    line = view.stdout.readline()
                    if not line:
                        break
                    lines.append(line)
            finally:
                view.terminate()
                rest = view.communicate(timeout=30)[0]
    about = [line for line in lines if str(taken) in line]
    assert len(about) == 1 and "taken" in about[0], lines  # one line, naming the port
    real = int(about[0].rsplit("port ", 1)[1].split()[0])
    assert real != taken and any(f"ws://127.0.0.1:{real}" in line for line in lines), lines
    assert "Traceback" not in "".join(lines) + rest


# ------------------------------------------------------------------------------------------- command lines

@pytest.mark.parametrize("bad", ["missing", "file"])
def test_a_bad_secrets_folder_is_one_line_and_exit_2(tmp_path, bad):
    path = tmp_path / "nope"
    if bad == "file":
        path.write_text("not a folder")
    env = {**ENV, "FACEFIND_SECRETS": str(path)}
    router = f"tcp/127.0.0.1:{free_port()}"  # one that listens: the secrets are what is wrong
    for argv in (["-m", "facefind_common.cli", "status", "--once", "--connect", router],
                 ["-m", "services.recorder", "--connect", router, "--out", str(tmp_path / "rec")]):
        with bus.open_session("router", listen=[router]):
            done = subprocess.run([sys.executable, *argv], cwd=tmp_path, env=env, capture_output=True, text=True,
                                  timeout=120)
        assert done.returncode == 2, (argv, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "FACEFIND_SECRETS" in lines[0] and str(path) in lines[0], (argv, done.stderr)


def test_a_secrets_folder_without_a_role_file_is_one_line_too(tmp_path, monkeypatch):
    folder = tmp_path / "s"
    auth.init_secrets(folder)
    (folder / "viewer.json").unlink()
    monkeypatch.setenv(auth.ENV, str(folder))
    with pytest.raises(SystemExit) as e:
        auth.client_settings("viewer")
    assert e.value.code == 2
    with pytest.raises(auth.SecretsError):  # an explicit folder (not the environment) keeps its error
        auth.client_settings("viewer", folder)


@pytest.mark.parametrize("host", ["", " ", "a b", "http://router", "-bad.example", "x" * 64 + ".example"])
def test_secrets_init_refuses_a_bad_host(tmp_path, capsys, host):
    with pytest.raises(SystemExit) as e:
        cli.main(["secrets", "init", str(tmp_path / "s"), "--tls", "--host", host])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--host" in err[0]
    assert not (tmp_path / "s").exists()
    with pytest.raises(auth.SecretsError):
        auth.init_secrets(tmp_path / "t", hosts=[host])


def test_secrets_init_accepts_names_and_addresses():
    assert [auth.host_name(h) for h in ("router", "cam-1.lab.example", "10.0.0.2", "::1", "host.")] == [
        "router", "cam-1.lab.example", "10.0.0.2", "::1", "host"]


def test_the_viewer_role_reads_but_cannot_publish_control(tmp_path, monkeypatch):
    folder = tmp_path / "secrets"
    auth.init_secrets(folder)
    monkeypatch.setenv(auth.ENV, str(folder))
    grant = auth.PERMISSIONS["viewer"]
    assert not grant.publish and not grant.answer and grant.own is None
    ep = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[ep], config_file=str(folder / "router.json5")), \
            client(ep, role="operator") as operator, client(ep, role="viewer") as viewer, \
            client(ep, role="learner") as learner:
        heard: list[str] = []
        sub = learner.declare_subscriber(bus.control_key("ptz"), lambda s: heard.append(s.payload.to_bytes().decode()))
        seen: list[bytes] = []
        vsub = viewer.declare_subscriber(bus.stats_key("ptz"), lambda s: seen.append(s.payload.to_bytes()))
        put_until(operator, bus.control_key("ptz"), b"operator", lambda: "operator" in heard, 10, "operator's control")
        for _ in range(20):  # the learner's subscription is known everywhere now: these reach the router
            viewer.put(bus.control_key("ptz"), b"viewer")
        put_until(operator, bus.control_key("ptz"), b"marker", lambda: "marker" in heard, 10, "the marker")
        put_until(learner, bus.stats_key("ptz", "learner"), stats("learner", updates=1), lambda: bool(seen), 10,
                  "the viewer reads stats")
        assert "viewer" not in heard  # the router refused it; the operator's, sent after, arrived
        sub.undeclare()
        vsub.undeclare()


# ----------------------------------------------------------------------------------------------------- camera

def _post(url: str) -> int:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, method="POST", data=b""), timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def test_emulator_has_no_fault_endpoint_without_faults():
    assert build_parser().parse_args([]).faults is False and build_parser().parse_args(["--faults"]).faults
    base = dict(serial_port=None, tcp_port=None, udp_port=None, fps=5, width=64, height=48)
    with CameraEmulator(EmulatorConfig(**base)) as emu:
        url = f"http://127.0.0.1:{emu.ports['http']}"
        assert _post(url + "/inject?fault=drop&count=5") == 404 and _post(url + "/clear") == 404
        assert emu.faults.snapshot() == []
        with urllib.request.urlopen(url + "/state", timeout=5) as r:  # the read-only state stays
            assert json.loads(r.read())["model"] == "EVI-D70"
    with CameraEmulator(EmulatorConfig(**base, fault_api=True)) as emu:
        assert _post(f"http://127.0.0.1:{emu.ports['http']}/inject?fault=drop&count=5") == 200


def test_compose_puts_the_camera_on_a_network_only_the_bridge_joins():
    import yaml

    compose = yaml.safe_load((REPO / "compose.yaml").read_text())
    assert compose["networks"]["camera"]["internal"] is True
    members = {name for name, s in compose["services"].items() if "camera" in s.get("networks", [])}
    assert members == {"camera-emulator", "bridge"}
    assert compose["services"]["camera-emulator"]["networks"] == ["camera"]  # not on the bus network


# -------------------------------------------------------------------------------------------------- recorder

def test_byte_rates_refuse_a_blob_and_bound_a_key():
    from facefind_common.recording.budget import MB, ByteRates, RateConfig, is_charged

    assert not ByteRates().admit("facefind/ptz/transitions/actor-x", 50 * MB, 0.0)  # the defaults: never fits
    rates = ByteRates(RateConfig(key_rate=1 * MB, key_burst=8 * MB, total_rate=8 * MB, total_burst=64 * MB))
    assert not rates.admit("facefind/ptz/transitions/actor-x", 50 * MB, 0.0)  # larger than any burst: never
    assert sum(rates.admit("facefind/ptz/transitions/actor-0", MB, 0.0) for _ in range(20)) == 8  # the burst
    assert rates.admit("facefind/ptz/transitions/actor-0", MB, 1.0)  # one second refills one MB
    assert rates.admit("facefind/ptz/transitions/actor-1", MB, 1.0)  # another key has its own bucket
    assert rates.refused == 13 and rates.refused_bytes == 62 * MB
    assert not is_charged("facefind/ptz/control") and not is_charged("facefind/ptz/eval")
    assert not is_charged("facefind/ptz/weights") and is_charged("facefind/ptz/stats/actor-0")


def test_a_full_backlog_drops_mirrors_first_and_control_last(tmp_path):
    import threading

    from facefind_common.recording import mcaplog

    writer = mcaplog.McapLogWriter(tmp_path / "p", wire.SCHEMAS, mcaplog.McapLogConfig(queue_max_messages=10))
    release = threading.Event()
    write = writer._write_item
    writer._write_item = lambda item: (release.wait(10), write(item))  # a stalled disk
    try:
        mirrors = sum(writer.write_stats(f"facefind/ptz/stats/actor-{i}/plot", {"x": 1}) for i in range(10))
        normal = sum(writer.write(bus.stats_key("ptz", "actor-0"), stats("actor-0", x=1)) for _ in range(10))
        control = sum(writer.write(bus.control_key("ptz"), wire.Control(command="pause").encode()) for _ in range(10))
        assert (mirrors, normal, control) == (5, 3, 2)  # LOW up to half the backlog, NORMAL to 80 %, HIGH all
    finally:
        release.set()
        writer.close()


def test_a_blob_flood_keeps_the_recording_under_its_cap_and_control_and_eval_recorded(router, tmp_path):
    from facefind_common.recording import mcaplog
    from services.recorder.recorder import Recorder, RecorderConfig

    endpoint = router  # a router process of its own (conftest): an in-process one after the live view's tests lost
    # the large messages here

    out = tmp_path / "rec"
    # The recorder's defaults refuse a 50 MB blob (its burst is 32 MB: test_byte_rates...); here blobs of 12 MB
    # against a burst of 8, the same refusal at a quarter of the bytes (a loaded 2-core machine moves 50 MB slowly).
    cfg = RecorderConfig(out=out, connect=(endpoint,), mirrors=False, max_total_mb=16.0, rotate_mb=4.0,
                         stats_s=0.5, key_burst_mb=8.0)
    blob = os.urandom(12 << 20)
    with client(endpoint) as rs, client(endpoint) as attacker, client(endpoint) as operator:
        recorder = Recorder(cfg, rs)
        try:
            eval_msg = wire.EvalResult(iteration=1, avg_steps=3.0, avg_reward=0.5, success_rate=0.9,
                                       optimality_gap=0.1, n_episodes=10).encode()
            control = wire.Control(command="checkpoint").encode()
            hello = stats("actor-0", x=1)  # first, until the recorder's subscription is known to both senders
            put_until(attacker, bus.stats_key("ptz", "actor-0"), hello, lambda: recorder.received >= 1, 20, "hello")
            put_until(operator, bus.stats_key("ptz", "operator"), hello, lambda: recorder.received >= 2, 20, "hello")
            blobs = [bus.declare_publisher(attacker, bus.transitions_key("ptz", f"actor-{i}")) for i in range(3)]
            for i in range(3):  # blobs on three of the actor identity's own keys (BLOCK, as actors send)
                blobs[i].put(blob)
                operator.put(bus.control_key("ptz"), control)
                operator.put(bus.eval_key("ptz"), eval_msg)
            wait_for(lambda: recorder.rates.refused >= 3 and recorder.received >= 8, 120,
                     f"the recorder saw the flood, control and eval ({recorder.rates.refused}, {recorder.received})")
        finally:
            recorder.close()
    files = sorted(out.glob("*.mcap"))
    assert sum(f.stat().st_size for f in files) <= 16 << 20
    topics = [m.topic for f in files for m in mcaplog.iter_messages(f)]
    assert topics.count(bus.control_key("ptz")) == 3 and topics.count(bus.eval_key("ptz")) == 3
    assert not [t for t in topics if "/transitions/" in t]
    drops = recorder.writer.stats()["drops_by_topic"]
    assert [drops.get(bus.transitions_key("ptz", f"actor-{i}"), 0) for i in range(3)] == [1, 1, 1]  # per key


def test_the_frame_store_is_lossless_and_stores_each_frame_once(tmp_path):
    from facefind_common.recording import mcaplog

    rng = np.random.default_rng(1)
    poses = rng.integers(0, 255, (30, 84, 84), np.uint8)  # a capture's frames: segments revisit them
    sent = []
    with mcaplog.McapLogWriter(tmp_path / "m", wire.SCHEMAS) as writer:
        for episode in range(40):
            n = int(rng.integers(1, 20))
            msg = wire.Transitions(
                rig="ptz", actor="actor-0", episode=episode, frames=poses[rng.integers(0, 30, n + 1)],
                actions=np.ones(n, np.uint8), rewards=np.full(n, -0.05, np.float32), terminated=np.zeros(n, bool),
                truncated=np.zeros(n, bool), weights_version=np.zeros(n, np.int64)).encode()
            sent.append(msg)
            assert writer.write(bus.transitions_key("ptz", "actor-0"), msg, 1_000 + episode)
        writer.write(bus.transitions_key("ptz", "actor-0"), b"\x93not a segment", 99_999)  # recorded as it came
    stats_ = writer.stats()
    assert stats_["frames_stored"] <= 30 and stats_["frames_reused"] > 0
    [path] = writer.paths
    got = [m.data for m in mcaplog.iter_messages(path, bus.transitions_key("ptz", "actor-0"))]
    assert got == [*sent, b"\x93not a segment"]  # byte for byte, in order
    summary = mcaplog.summarize(path)  # the messages as received; the store's records counted apart
    assert mcaplog.FRAMES_TOPIC not in summary["counts"] and summary["stored_frames"] == stats_["frames_stored"]
    assert summary["counts"][bus.transitions_key("ptz", "actor-0")] == 41 and summary["bad_refs"] == 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a killed recorder's file
    partial = [m.data for m in mcaplog.iter_messages(cut) if m.topic.endswith("actor-0")]
    assert partial == sent[: len(partial)]
    fixed = tmp_path / "fixed.mcap"
    mcaplog.recover(path, fixed)
    assert [m.data for m in mcaplog.iter_messages(fixed, bus.transitions_key("ptz", "actor-0"))] == got
