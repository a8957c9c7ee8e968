"""The PTZ bridge end to end on the camera emulator with the pybullet PTZ scene as its video.

The emulator speaks VISCA over UDP and streams MJPEG on ephemeral loopback ports; frames are 390x240, the
live-sim env renders the same size, and the env is the reference the bridge must agree with. Every wait
is bounded (driver deadlines, frame timeouts, wait_until).
"""

from __future__ import annotations

import base64
import json
import math
import select
import socket
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest
import torch
from netutil import free_port, wait_until

from facefind_common.camera import emulator as emu_mod
from facefind_common.camera import visca
from facefind_common.camera.driver import DriverConfig, PTZCamera
from facefind_common.camera.frames import Grabber
from facefind_common.core.mdp import TAU
from facefind_common.envs.env import make_replay_env, make_sim_env
from facefind_common.rl.network import QNetwork
from facefind_common.runtime.actor import ActorConfig, Policy
from facefind_common.transport import bus, wire
from services.camera_emulator.simcam import SimFrames
from services.ptz_bridge import __main__ as cli
from services.ptz_bridge.bridge import Bridge, CameraWorld, WorldConfig, find_key, run_episode

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(90)

WIDTH, HEIGHT = 390, 240
# Person 0's face is centred (ratio <= tau) around grid pose (14, 14). From (10, 6) this script takes a
# detour and gets to (13, 14) in 6 steps; every pose on the way is far from the threshold (ratio 0.033 at
# the end; (12, 14) and (12, 15), at 0.060, are too close to tau = 0.0625 for JPEG-noisy frames to agree
# with the raw render every time). The env decides what the right answer is.
START = (10, 6)
ACTIONS = [3, 7, 5, 5, 6, 3]
MARGIN = 0.006  # success is compared where the ratio is farther than this from tau (the noise of a box)
FAST = DriverConfig(ack_timeout_s=0.5, udp_retry_s=0.1, udp_retries=3, completion_margin_s=1.0)




class SimCam:
    """`python -m services.camera_emulator` in its own process, as `facefind up` runs it: pybullet holds the
    GIL while it renders, so in-process it would starve the bridge's grabber thread (stale frames)."""

    def __init__(self):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.camera_emulator", "--persons", "0", "--serial-port", "-1",
             "--tcp-port", "0", "--udp-port", "0", "--http-port", "0", "--size", f"{WIDTH}x{HEIGHT}",
             "--time-scale", "0.05", "--jpeg-quality", "90", "--run-for", "300"],
            cwd=REPO, stdout=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 30.0)
        if not ready:
            self.proc.kill()
            raise RuntimeError("simcam did not print its URLs within 30 s")
        self.urls = json.loads(self.proc.stdout.readline())

    def state(self) -> dict:
        with urllib.request.urlopen(self.urls["control"], timeout=5.0) as r:
            return json.loads(r.read())

    def close(self) -> int:
        self.proc.terminate()
        return self.proc.wait(10)


@pytest.fixture(scope="module")
def emu():
    cam = SimCam()
    try:
        yield cam
    finally:
        assert cam.close() == 0  # SIGTERM: a clean exit


@pytest.fixture(scope="module")
def sim_env():
    env = make_sim_env("ptz", (0,), width=WIDTH, height=HEIGHT)
    yield env
    env.close()


def make_world(emu, **config) -> CameraWorld:
    return CameraWorld(PTZCamera(emu.urls["udp"], config=FAST), Grabber(emu.urls["mjpeg"]), WorldConfig(**config))


@pytest.fixture(scope="module")
def world(emu):
    w = make_world(emu)
    yield w
    w.close()


def scripted(actions):
    """A chooser for run_episode: the next scripted action (weights version -1)."""
    it = iter(actions)
    return lambda obs: (next(it), -1)


def _from(actions):
    """The same script as an env chooser."""
    it = iter(actions)
    return lambda obs: next(it)


def env_rollout(env, flat: int, choose) -> list[dict]:
    obs, info = env.reset(options={"start": flat})
    out = []
    for _ in range(env.max_steps):
        action = choose(obs)
        obs, r, term, trunc, info = env.step(action)
        out.append({"action": action, "pose": info["pose"], "reward": r, "terminated": term, "truncated": trunc,
                    "out_of_range": info["out_of_range"], "state": obs[:, :, 0]})
        if term or trunc:
            break
    return out


def bridge_rollout(ep) -> list[dict]:
    return [{"action": a, "pose": s.obs.pose, "reward": s.reward, "terminated": s.terminated,
             "truncated": s.truncated, "out_of_range": s.out_of_range, "state": s.obs.state}
            for a, s in zip(ep.actions, ep.steps, strict=True)]


def assert_same_mdp(bridge: list[dict], env: list[dict]) -> None:
    keys = ("action", "pose", "reward", "terminated", "truncated", "out_of_range")
    assert [tuple(b[k] for k in keys) for b in bridge] == [tuple(e[k] for k in keys) for e in env]
    for i, (b, e) in enumerate(zip(bridge, env, strict=True)):  # the same picture, through JPEG and noise
        d = np.abs(b["state"].astype(int) - e["state"].astype(int))
        assert d.max() <= 8, (i, int((d > 20).sum()), np.argwhere(d > 20)[:10].tolist())


def test_defaults_of_the_bridge_point_at_the_emulators_defaults():
    emu_defaults = emu_mod.build_parser().parse_args([])
    bridge_defaults = cli.build_parser().parse_args([])
    assert bridge_defaults.camera == f"visca-udp://127.0.0.1:{emu_defaults.udp_port}"
    assert bridge_defaults.video == f"http://127.0.0.1:{emu_defaults.http_port}/stream.mjpg"
    assert bridge_defaults.connect is None and bridge_defaults.mode == "collect"


def test_a_malformed_camera_url_is_a_clear_error(capsys):
    assert cli.main(["--camera", "ftp://127.0.0.1:1", "--mode", "sweep"]) == 2
    assert "unknown transport scheme" in capsys.readouterr().err


@pytest.mark.parametrize("flags, why", [(["--epsilon", "greedy"], "--epsilon: must be apex, linear"),
                                        (["--epsilon", "1.5"], "--epsilon: must be apex, linear"),
                                        (["--epsilon", "apex", "--index", "2", "--n-actors", "2"], "--index 2"),
                                        (["--max-epsilon", "1.5"], "--max-epsilon: must be an epsilon in [0, 1]"),
                                        (["--epsilon", "0.9"], "--epsilon 0.9 is above --max-epsilon 0.5"),
                                        (["--progress-every", "-1"], "--progress-every")])
def test_bad_acting_flags_are_refused_before_the_camera_is_opened(flags, why, capsys):
    """Exit 2 with the reason, at parse time: no camera is reachable at port 1, so a later failure would
    show as a camera error (or, before, as a crash at the first epsilon-greedy action)."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--camera", "visca-udp://127.0.0.1:1", "--connect-timeout", "0.1", *flags])
    assert exit_info.value.code == 2 and why in capsys.readouterr().err


def test_table1_actions_are_32_and_128_units(world):
    # pan_sign -1: the MDP's +pan turns left like the sim rig, VISCA's +pan turns right
    assert world.action_units == ((0, -128), (0, -32), (0, 32), (0, 128), (128, 0), (32, 0), (-32, 0), (-128, 0))
    assert world.units[world.grid.flat((0, 0))] == (400, -400)  # pan -pi/6 (sim) = VISCA +30 deg


def test_fixed_actions_give_the_live_sims_poses_actions_and_rewards(world, sim_env):
    flat = world.grid.flat(START)
    ep = run_episode(world, scripted(ACTIONS), world.reset(flat))
    ref = env_rollout(sim_env, flat, _from(ACTIONS))
    assert ep.outcome == "success" and len(ep.steps) == 6
    assert_same_mdp(bridge_rollout(ep), ref)
    for s in ep.steps:  # the camera reported the commanded pose (the emulator is exact)
        assert s.obs.units == world.units[s.obs.flat]
        assert s.obs.frames_waited >= 3  # two frames after each completion are thrown away


def test_out_of_range_sends_nothing_and_ends_like_the_sim(world, emu, sim_env):
    flat = world.grid.flat((1, 20))
    start = world.reset(flat)
    moves = ("AbsolutePosition", "RelativePosition")
    counters = emu.state()["counters"]
    ep = run_episode(world, scripted([5, 4]), start)  # pan +1 step (sim left = VISCA right), then -4: off the grid
    assert ep.outcome == "failure" and ep.reason == "out_of_range"
    assert_same_mdp(bridge_rollout(ep), env_rollout(sim_env, flat, _from([5, 4])))
    assert ep.steps[-1].reward == -1.0 and ep.steps[-1].obs is ep.steps[0].obs
    # one move (+ its inquiry) for the first step, nothing at all for the out-of-range one
    after = emu.state()["counters"]
    assert sum(after.get(k, 0) - counters.get(k, 0) for k in moves) == 1
    assert after["packets"] - counters["packets"] == 2


def test_greedy_policy_with_fixed_weights_matches_the_live_sim(world, sim_env):
    torch.manual_seed(5)  # this network pans up through detected, non-centred poses and leaves after 10 steps;
    policy = Policy()  # its best action beats the second by > 0.03, far above what JPEG noise moves
    flat = world.grid.flat(START)
    ep = run_episode(world, lambda obs: (int(policy.act(obs.state[None])[0]), 0), world.reset(flat))
    ref = env_rollout(sim_env, flat, lambda obs: int(policy.act(obs[None])[0]))
    assert len(ep.steps) == 10 and ep.reason == "out_of_range"
    assert_same_mdp(bridge_rollout(ep), ref)


# ---------------------------------------------------------------------------------------------- through Zenoh

@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint]):
        yield endpoint


def test_collect_and_find_over_zenoh(emu, router):
    weights = wire.Weights.from_state_dict(QNetwork().state_dict(), version=7, run="test-run")
    with bus.open_session("client", connect=[router]) as test, bus.open_session("client", connect=[router]) as s:
        learner = bus.declare_alive(test, "ptz", "learner")  # the bridge buffers while no learner is alive
        weights_pub = bus.WeightsPublisher(test, "ptz")
        weights_pub.publish(weights)
        transitions = bus.Inbox(test, bus.transitions_key("ptz", "bridge"), expect=wire.Transitions)
        episodes = bus.Inbox(test, bus.episodes_key("ptz", "bridge"), expect=wire.EpisodeStats)
        stats = bus.Inbox(test, bus.stats_key("ptz", "bridge"), expect=wire.Stats)
        members = bus.Membership(test, "ptz")
        cfg = ActorConfig(rig="ptz", actor_id="bridge", env="camera", epsilon="0.5", max_episodes=2, seed=1)
        world = make_world(emu, max_steps=4)
        bridge = Bridge(cfg, s, world)
        try:
            assert members.wait_until(lambda live: {"bridge", "learner"} <= live, 5)
            wait_until(lambda: bridge.learner_present(), 5, "the bridge to see the learner")
            wait_until(lambda: bridge.poll_weights() or bridge.policy.version == 7, 10, "the bridge to get weights")
            bridge.run()  # two episodes, then returns
            got_eps = [episodes.get(5.0) for _ in range(2)]
            assert all(e is not None for e in got_eps)
            assert all(e.real and e.actor == "bridge" and e.weights_version == 7 for e in got_eps)
            segs = []
            while (m := transitions.get(2.0 if not segs else 0.5)) is not None:
                segs.append(m)
            assert sum(m.n_steps for m in segs) == sum(e.steps for e in got_eps)
            grid_poses = {tuple(np.float32(v) for v in p) for p in world.poses}
            for m in segs:
                assert m.real and m.rig == "ptz" and m.run == "test-run"
                assert m.frames.shape[1:] == (84, 84) and m.poses.shape == (m.n_steps + 1, 2)
                assert all(tuple(p) in grid_poses for p in m.poses)
                known = m.faces[~np.isnan(m.faces)]
                assert ((known >= 0) & (known <= 1)).all()
                assert (m.weights_version == 7).all()
                assert m.terminated[-1] or m.truncated[-1]
            wait_until(lambda: any(v.values.get("episodes") == 2 for v in stats.drain()), 10, "bridge Stats")
            last = bridge.stats(0.0)
            assert last["aborted_episodes"] == 0 and last["frames_after_move/mean"] >= 3
            assert last["step_ms/p50"] > 0

            # find: one greedy episode from where the camera is, on demand
            thread = threading.Thread(target=bridge.run_find, daemon=True)
            thread.start()
            replies = list(test.get(find_key() + "?max_steps=3", timeout=30.0))
            as_json = list(test.get(find_key() + "?max_steps=1;format=json", timeout=30.0))
            bad = list(test.get(find_key() + "?max_steps=zero", timeout=10.0))
            bridge.stop.set()
            thread.join(10)
            assert bad and bad[0].err is not None  # a bad parameter is answered, not crashed on
            js = json.loads(as_json[0].ok.payload.to_bytes())
            assert js["steps"] <= 1 and base64.b64decode(js["jpeg"])[:2] == b"\xff\xd8"  # a JPEG
            assert len(replies) == 1 and replies[0].ok is not None
            answer = msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False)
            assert answer["outcome"] in ("success", "failure") and 0 <= answer["steps"] <= 3
            assert answer["weights_version"] == 7
            assert tuple(np.float32(v) for v in answer["final_pose"]) in grid_poses
            image = cv2.imdecode(np.frombuffer(answer["jpeg"], np.uint8), cv2.IMREAD_COLOR)
            assert image.shape == (HEIGHT, WIDTH, 3)
            assert answer["success"] == (answer["ratio"] is not None and answer["ratio"] <= TAU)
        finally:
            bridge.stop.set()
            bridge.close()
            for x in (transitions, episodes, stats, members, weights_pub):
                x.close()
            learner.undeclare()


def other_controller_moves(emu, pan: int, tilt: int) -> None:
    """Another controller on another transport of the camera (raw VISCA over TCP, no driver): an absolute
    pan-tilt move, waited for (ACK, then completion)."""
    host, port = emu.urls["tcp"].removeprefix("visca-tcp://").split(":")
    framer, got = visca.PacketFramer(), []
    with socket.create_connection((host, int(port)), timeout=5.0) as sock:
        sock.sendall(visca.encode(visca.AbsolutePosition(pan, tilt, 0x18, 0x17)))
        while len(got) < 2:  # bounded by the socket timeout
            data = sock.recv(64)
            assert data, "the camera closed the link"
            got.extend(framer.feed(data))
    assert got[0][1] >> 4 == 4 and got[1][1] >> 4 == 5, [g.hex() for g in got]  # ACK, completion


def test_every_find_starts_where_the_camera_points(emu, router):
    """Issue 17: between finds another controller moves the camera; each find asks where it points, starts
    there without moving it (on the grid) or moves to the nearest grid pose first (off the grid), and counts
    its steps from that start."""
    torch.manual_seed(5)  # the bridge's policy (no weights): the same greedy actions every run
    with bus.open_session("client", connect=[router]) as s:
        world = make_world(emu)
        bridge = Bridge(ActorConfig(rig="ptz", actor_id="bridge", env="camera"), s, world)
        try:
            def check(reply, index, located, moved):
                assert reply["outcome"] != "aborted", reply.get("error")
                assert reply["start_index"] == list(index) and reply["moved_to_grid"] is moved
                assert reply["located_pose_units"] == list(located)
                flat = world.grid.flat(index)
                assert tuple(reply["start_pose_units"]) == world.units[flat]
                assert reply["start_pose"] == pytest.approx(world.poses[flat])
                for action in reply["actions"]:  # the steps walk the grid from the start, one action each
                    nxt = world.table[flat][action]
                    flat = flat if nxt < 0 else nxt
                assert reply["steps"] == len(reply["actions"]) <= 3
                assert reply["final_index"] == list(world.grid.unflat(flat))
                assert tuple(reply["final_pose_units"]) == world.units[flat]

            moves = lambda: emu.state()["counters"].get("AbsolutePosition", 0)  # noqa: E731
            a, b = (10, 6), (20, 30)
            other_controller_moves(emu, *world.units[world.grid.flat(a)])
            before = moves()
            first = bridge.find(3)
            check(first, a, world.units[world.grid.flat(a)], False)
            assert moves() == before  # on the grid: no move before the episode (its steps are relative)
            assert first["final_index"] != list(b)

            other_controller_moves(emu, *world.units[world.grid.flat(b)])
            second = bridge.find(3)
            check(second, b, world.units[world.grid.flat(b)], False)

            off = (world.units[world.grid.flat(a)][0] + 9, world.units[world.grid.flat(a)][1] - 7)
            other_controller_moves(emu, *off)
            before = moves()
            third = bridge.find(3)
            check(third, a, off, True)  # 9 and 7 units off: more than the tolerance, so to the grid first
            assert moves() >= before + 1
        finally:
            bridge.close()


# ---------------------------------------------------------------------------------------------------- sweep

def test_sweep_writes_a_capture_that_replays_like_the_live_sim(emu, sim_env, tmp_path):
    out = tmp_path / "ptz-real.mcap"
    rc = cli.main(["--mode", "sweep", "--camera", emu.urls["udp"], "--video", emu.urls["mjpeg"],
                   "--pan-slice", "12:15", "--tilt-slice", "13:16", "--person", "0", "--out", str(out),
                   "--no-progress", "--log-level", "WARNING"])
    assert rc == 0 and out.exists()
    env = make_replay_env(out, rig="ptz", persons=[0])
    data = env.world.data
    assert data.grid.shape == (3, 3) and data.meta["camera"]["source"] == "visca"
    assert data.meta["scenes"] == [{"person": 0, "variant": 0}]
    live = sim_env.world
    full = sim_env.grid
    for i in range(3):
        for j in range(3):
            flat, full_flat = data.grid.flat((i, j)), full.flat((12 + i, 13 + j))
            assert data.grid.pose((i, j)) == pytest.approx(full.pose((12 + i, 13 + j)), abs=1e-12)
            state, ratio, _, _ = live.observe(0, full_flat)
            assert np.abs(data.states[0, flat].astype(int) - state.astype(int)).max() <= 8
            if ratio is not None and abs(ratio - TAU) > MARGIN:
                assert bool(data.success()[0, flat]) == (ratio <= TAU)
                assert data.ratio[0, flat] == pytest.approx(ratio, abs=MARGIN)
    assert data.success()[0].any() and not data.success()[0].all()
    start = int(env.start_ids("train").tolist()[0]) if len(env.start_ids("train")) else int(env.start_ids("eval")[0])
    obs, info = env.reset(options={"start": start})
    assert obs.shape == (84, 84, 1) and not info["success"]


# ---------------------------------------------------------------------------------------------------- simcam

def test_simcam_frames_are_the_sim_rigs_frames_in_visca_conventions(sim_env):
    frames = SimFrames(0, 0, WIDTH, HEIGHT, noise=0)
    try:
        grid = sim_env.grid
        for index in ((0, 0), START, (25, 45)):
            pose = grid.pose(index)
            pan_units, tilt_units = -round(math.degrees(pose["pan"]) / 0.075), round(math.degrees(pose["tilt"]) / 0.075)
            rgb = frames(math.radians(pan_units * 0.075), math.radians(tilt_units * 0.075))
            assert np.array_equal(rgb, sim_env.world.rig(0).render(pose).rgb)  # bit for bit: snapped to the grid
        noisy = SimFrames(0, 0, WIDTH, HEIGHT, noise=1)
        try:
            a, b = noisy(0.0, 0.0), noisy(0.0, 0.0)
            assert not np.array_equal(a, b) and np.abs(a.astype(int) - b.astype(int)).max() <= 2
        finally:
            noisy.close()
        assert frames(0.0, math.radians(89.0)).std() == 0  # outside the rig's range: flat grey, no crash
    finally:
        frames.close()
