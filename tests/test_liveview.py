"""The live view (services/liveview) seen by an independent client: Foxglove's @foxglove/ws-protocol in node
(tests/node/liveview_client.mjs) lists its channels and decodes a camera image and its annotations (protobuf,
from the advertised FileDescriptorSet), a step with Q-values, the bridge's pan/tilt and a learner curve.

router + `python -m services.liveview` + a feeder here (synthetic Transitions, Stats, EvalResult, Weights: no
training). Needs node and `npm ci --prefix tests/node --ignore-scripts` (CI runs it); skipped otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from netutil import free_port

from facefind_common.core.mdp import TAU
from facefind_common.transport import bus, wire
from services.liveview.liveview import FramePacer, centring_ratio

REPO = Path(__file__).resolve().parents[1]
NODE_DIR = REPO / "tests" / "node"
NODE = shutil.which("node")
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", "FACEFIND_SECRETS": ""}
RIG = "ptz"
FACE = (0.40, 0.30, 0.20, 0.25)  # normalised x, y, w, h of the synthetic face box
pytestmark = pytest.mark.timeout(120)

needs_node = pytest.mark.skipif(
    NODE is None or not (NODE_DIR / "node_modules" / "@foxglove" / "ws-protocol").is_dir(),
    reason="node is not installed" if NODE is None else
    "tests/node/node_modules missing: run `npm ci --prefix tests/node --ignore-scripts`")


def segment(actor: str, episode: int, real: bool = False, t: int = 4) -> wire.Transitions:
    rng = np.random.default_rng(episode)
    faces = np.tile(np.asarray(FACE, np.float32), (t + 1, 1))
    faces[-1] = np.nan  # no face on the last frame
    poses = np.tile(np.asarray([0.3, -0.1], np.float32), (t + 1, 1))
    return wire.Transitions(
        rig=RIG, actor=actor, episode=episode, frames=rng.integers(0, 255, (t + 1, 84, 84), np.uint8),
        actions=np.arange(t, dtype=np.uint8) % 8, rewards=np.full(t, -0.1, np.float32),
        terminated=np.zeros(t, bool), truncated=np.zeros(t, bool), weights_version=np.full(t, 7, np.int64),
        faces=faces, poses=poses, real=real)


def test_pacer_drops_a_segment_not_yet_shown_and_never_exceeds_its_rate():
    pacer = FramePacer(max_fps=10.0)
    pacer.offer(segment("a", 1))
    shown = [pacer.due(t) for t in (0.0, 0.05, 0.1)]  # 0.05: too soon after 0.0
    assert [len(s) for s in shown] == [1, 0, 1]
    pacer.offer(segment("a", 2))  # 2 of episode 1's 4 new frames never shown: dropped, not queued
    assert pacer.dropped_frames == 2  # (its 5th frame is the next segment's first)
    (source, msg, i), = pacer.due(0.2)
    assert (source, msg.episode, i) == ("a", 2, 0)


def test_centring_ratio_is_the_mdps_on_the_state():
    assert centring_ratio((32.0, 32.0, 20.0, 20.0)) == 0.0
    assert centring_ratio((42.0 + TAU * 168 - 1, 32.0, 0.0, 20.0)) < TAU < centring_ratio((52.0, 32.0, 2.0, 20.0))


def feed(endpoint: str, stop: threading.Event) -> None:
    """What a short run puts on the bus: an actor's and the bridge's segments, learner stats, an evaluation
    and weights (version 7), until `stop` (at most 90 s)."""
    import torch

    from facefind_common.rl.network import QNetwork

    torch.manual_seed(0)
    weights = wire.Weights.from_state_dict(QNetwork().state_dict(), version=7, run="test")
    with bus.open_session("client", connect=[endpoint]) as s, bus.WeightsPublisher(s, RIG) as wpub:
        pubs = {kind: bus.declare_publisher(s, key) for kind, key in (
            ("actor", bus.transitions_key(RIG, "actor-0")), ("bridge", bus.transitions_key(RIG, "bridge")),
            ("stats", bus.stats_key(RIG, "learner")), ("eval", bus.eval_key(RIG)))}
        token = bus.declare_alive(s, RIG, "learner")
        deadline = time.monotonic() + 90
        episode = 0
        while not stop.wait(0.1) and time.monotonic() < deadline:
            episode += 1
            wpub.publish(weights)
            pubs["actor"].put(segment("actor-0", episode).encode())
            pubs["bridge"].put(segment("bridge", episode, real=True).encode())
            pubs["stats"].put(wire.Stats(component="learner", values={
                "loss": 0.25, "mean_q": 1.5, "updates": episode, "updates_per_s": 12.0, "replay_size": 900,
                "replay_ratio": 31.0, "epsilon": 0.5}).encode())
            pubs["eval"].put(wire.EvalResult(iteration=episode, avg_steps=4.0, avg_reward=0.5, success_rate=0.75,
                                             optimality_gap=1.0, n_episodes=4).encode())
        token.undeclare()


@needs_node
def test_an_independent_client_decodes_camera_annotations_steps_and_curves(router):
    port = free_port()
    view = subprocess.Popen([sys.executable, "-m", "services.liveview", "--rig", RIG, "--connect", router,
                             "--port", str(port), "--progress-every", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=ENV)
    stop = threading.Event()
    feeder = threading.Thread(target=feed, args=(router, stop), daemon=True)
    try:
        line = view.stdout.readline()  # torch's import takes a while on a busy machine
        assert f"ws://127.0.0.1:{port}" in line, line
        feeder.start()
        # A stalled viewer (subscribed to everything, its socket never read again) must not hold up the others.
        stalled = subprocess.Popen([NODE, str(NODE_DIR / "liveview_client.mjs"), f"ws://127.0.0.1:{port}", "70",
                                    "--stall"], stdout=subprocess.PIPE, text=True)
        assert json.loads(stalled.stdout.readline())["channels"] >= 6
        suffixes = ["actor-0/image", "actor-0/annotations", "actor-0/step", "bridge/step", "learner/plot",
                    "eval/plot", "membership/live"]
        done = subprocess.run([NODE, str(NODE_DIR / "liveview_client.mjs"), f"ws://127.0.0.1:{port}", "60",
                               *suffixes], capture_output=True, text=True, timeout=90, check=False)
        assert done.returncode == 0, done.stdout + done.stderr
        out = json.loads(done.stdout)
        assert stalled.poll() is None  # still connected, still not reading
    finally:
        stop.set()
        if "stalled" in locals():
            stalled.kill()
            stalled.communicate(timeout=10)
        view.terminate()
        rest = view.communicate(timeout=20)[0]
        feeder.join(10)
    assert view.returncode == 0, rest

    channels = {c["topic"]: c for c in out["channels"]}
    image_topic = f"facefind/{RIG}/transitions/actor-0/image"
    assert channels[image_topic]["schemaName"] == "foxglove.CompressedImage"
    assert channels[image_topic]["encoding"] == "protobuf"
    assert channels[f"facefind/{RIG}/transitions/actor-0/annotations"]["schemaName"] == "foxglove.ImageAnnotations"
    # the layout's topics are all advertised: it opens the live view as it is
    layout = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    missing = {_shape(t) for t in _topics(layout)} - {_shape(t) for t in channels}
    assert not missing, missing

    d = out["decoded"]
    image = d["actor-0/image"]["message"]
    assert image["format"] == "jpeg" and image["data"]["magic"] == "ffd8ff" and image["data"]["bytes"] > 100
    assert image["frame_id"].startswith("actor-0/episode-")

    notes = d["actor-0/annotations"]["message"]
    circle, = notes["circles"]
    assert circle["diameter"] == pytest.approx(2 * TAU * 168)
    assert (circle["position"]["x"], circle["position"]["y"]) == (42.0, 42.0)
    boxes = [p for p in notes["points"] if len(p["points"]) == 4 and p["type"] == 2]  # LINE_LOOP
    step = d["actor-0/step"]["message"]
    # a segment's last frame (no face here) is the next one's first: never shown unless the episode ends there
    assert step["action"] is not None and step["face"]
    box, = boxes
    xs = sorted({round(p["x"], 3) for p in box["points"]})
    assert xs == pytest.approx([FACE[0] * 84, (FACE[0] + FACE[2]) * 84], abs=1e-3)
    assert any(t["text"].startswith("a") and ": " in t["text"] and " r -0.10" in t["text"] for t in notes["texts"])
    assert step["source"] == "actor-0" and step["weights_version"] in (7, None)
    assert step["q_version"] == 7 and len(step["q_values"]) == 8  # the view's own network, the feeder's weights
    ptz = d["bridge/step"]["message"]["ptz"]
    assert ptz["pan_rad"] == pytest.approx(0.3) and ptz["pan_units"] == round(np.degrees(-0.3) / 0.075)
    assert ptz["soft_limits"]["pan_units"][0] < ptz["pan_units"] < ptz["soft_limits"]["pan_units"][1]
    learner = d["learner/plot"]["message"]
    assert learner["loss"] == 0.25 and learner["updates_per_s"] == 12.0 and learner["replay_ratio"] == 31.0
    assert d["eval/plot"]["message"]["success_rate"] == 0.75
    assert "learner" in d["membership/live"]["message"]["live"]


def _shape(topic: str) -> str:
    """A topic with its source/component id as *: the layout names actor-1, the feeder only actor-0."""
    parts = topic.split("/")
    if len(parts) > 3 and parts[2] in ("transitions", "stats", "episodes"):
        parts[3] = "*"
    return "/".join(parts)


def _topics(node) -> Iterator[str]:
    """Every facefind topic a layout names (topicPath values, topic fields)."""
    if isinstance(node, dict):
        for v in node.values():
            yield from _topics(v)
    elif isinstance(node, list):
        for v in node:
            yield from _topics(v)
    elif isinstance(node, str) and node.startswith("facefind/"):
        yield node.split(".", 1)[0]


def test_up_and_compose_start_the_live_view(tmp_path):
    import yaml

    from facefind_common.ops.up import UpConfig, commands
    from services.liveview.liveview import parse_args

    argv = commands(UpConfig(port=7500), tmp_path)["liveview"]
    assert argv[1:3] == ["-m", "services.liveview"]
    cfg = parse_args(argv[3:])
    assert (cfg.rig, cfg.connect, cfg.host, cfg.port) == ("ptz", ("tcp/127.0.0.1:7500",), "127.0.0.1", 8765)
    assert "liveview" not in commands(UpConfig(live_view_port=None), tmp_path)
    service = yaml.safe_load((REPO / "compose.yaml").read_text())["services"]["liveview"]
    assert service["ports"] == ["127.0.0.1:8765:8765"]  # published on this machine only
    cfg = parse_args(service["command"][3:])
    assert (cfg.connect, cfg.host, cfg.port) == (("tcp/router:7447",), "0.0.0.0", 8765)
