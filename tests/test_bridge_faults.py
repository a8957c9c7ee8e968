"""The bridge under injected camera faults, one test per fault of the emulator (drop, delay, corrupt, close,
error, freeze), plus a camera that stays stuck and a video that never comes.

The emulator draws its test pattern with a pose stamp (emulator.stamp_pose), so every observation the
bridge returns is checked against the pose it claims: a transition whose frame shows another pose than
the verified one would fail `assert_verified`. Loopback, ephemeral ports, every wait bounded by the
driver's deadlines and the frame timeouts below.
"""

from __future__ import annotations

import io
import logging
import time

import numpy as np
import pytest
from netutil import free_port, wait_until

from facefind_common.camera.driver import DriverConfig, PTZCamera
from facefind_common.camera.emulator import CameraEmulator, EmulatorConfig, read_pose_stamp
from facefind_common.camera.frames import FreshConfig, Grabber, GrabberConfig
from facefind_common.runtime.actor import ActorConfig
from facefind_common.transport import bus, wire
from facefind_common.utils.progress import ProgressLine
from services.ptz_bridge.bridge import Bridge, BridgeConfig, CameraStuck, CameraWorld, WorldConfig, run_episode

pytestmark = pytest.mark.timeout(60)

FAST = DriverConfig(ack_timeout_s=0.3, udp_retry_s=0.05, udp_retries=3, completion_margin_s=0.3,
                    busy_timeout_s=1.0)
START = (10, 20)  # grid indices, well inside the range (the test pattern's face is off-centre there)
ACTIONS = [6, 2, 5, 1]  # four one-step moves, none out of range: the episode is truncated after them
WORLD = WorldConfig(reconnect_tries=2, reconnect_backoff_s=0.05, max_steps=len(ACTIONS),
                    fresh=FreshConfig(freeze_frames=5, timeout_s=1.0))



@pytest.fixture(scope="module")
def emu():
    cfg = EmulatorConfig(time_scale=0.05, width=320, height=240, fps=30, scene="face", serial_port=None)
    with CameraEmulator(cfg) as e:
        yield e


@pytest.fixture(autouse=True)
def _fresh(emu):
    emu.reset()
    yield
    emu.reset()


def make_world(emu, link: str = "udp", video: str | None = None) -> CameraWorld:
    return CameraWorld(PTZCamera(emu.urls[link], config=FAST), Grabber(video or emu.urls["mjpeg"]), WORLD)


@pytest.fixture(params=["udp", "tcp"])
def world(request, emu):
    w = make_world(emu, request.param)
    yield w
    w.close()


def scripted(actions, before_step=None):
    """run_episode chooser; before_step(i) runs just before step i is taken (to inject a fault there)."""
    actions = list(actions)
    state = {"i": 0}

    def choose(obs):
        i = state["i"]
        state["i"] += 1
        if before_step is not None:
            before_step(i)
        return actions[i], 0

    return choose


def assert_verified(world: CameraWorld, ep) -> None:
    """Every observation shows (pose stamp) and reports (inquiry) the grid pose it is labelled with."""
    for obs in [ep.start] + [s.obs for s in ep.steps]:
        target = world.units[obs.flat]
        assert read_pose_stamp(obs.frame.rgb) == target, f"frame of pose {obs.flat} shows another pose"
        assert max(abs(obs.units[0] - target[0]), abs(obs.units[1] - target[1])) <= world.config.tolerance_units


def run_with_fault(world, emu, at_step: int, fault: str, count: int = 1, actions=ACTIONS, **params):
    start = world.reset(world.grid.flat(START))
    ep = run_episode(world, scripted(actions, lambda i: i == at_step and emu.inject(fault, count, **params)),
                     start)
    return ep


def recovered(world, ep) -> None:
    assert not ep.aborted, ep.reason
    assert len(ep.steps) == len(ACTIONS)
    assert_verified(world, ep)
    flat = world.grid.flat(START)  # the camera ended where the script leads, as with no fault at all
    for a in ACTIONS:
        flat = world.table[flat][a]
    assert ep.final.flat == flat and [s.obs.flat for s in ep.steps][-1] == flat


# ----------------------------------------------------------------------------------------- recovering faults

def test_dropped_ack_is_recovered(world, emu):
    ep = run_with_fault(world, emu, 1, "drop", match="ack")
    recovered(world, ep)
    assert emu.counters["dropped_replies"] == 1
    if world.camera.transport.retransmits:  # UDP: the completion (or a same-sequence resend) stands in for it
        assert world.counters["camera_timeout"] == 0
    else:  # a stream link times out; the inquiry shows the move ran, so it is not sent again
        assert world.counters["camera_timeout"] == 1
    assert emu.counters["RelativePosition"] + emu.counters["AbsolutePosition"] == len(ACTIONS) + 1


def test_dropped_completion_is_recovered(world, emu):
    ep = run_with_fault(world, emu, 2, "drop", match="completion")
    recovered(world, ep)
    assert emu.counters["dropped_replies"] == 1
    assert world.counters["camera_timeout"] == 1  # no completion: the inquiry found the camera there


def test_delayed_reply_past_the_deadline_is_recovered(world, emu):
    ep = run_with_fault(world, emu, 1, "delay", match="ack", seconds=0.6)  # ACK deadline 0.3 s (UDP: 0.2 s)
    recovered(world, ep)
    assert emu.counters["delayed_replies"] == 1
    if world.camera.transport.retransmits:  # the completion, matched by sequence number, stood in for it
        assert world.counters["camera_timeout"] == 0
    else:
        assert world.counters["camera_timeout"] == 1
    assert emu.counters["RelativePosition"] + emu.counters["AbsolutePosition"] == len(ACTIONS) + 1


def test_corrupt_replies_are_dropped_and_recovered(world, emu):
    ep = run_with_fault(world, emu, 1, "corrupt", count=2)
    recovered(world, ep)
    assert emu.counters["corrupted_replies"] == 2
    assert world.camera.stats.malformed >= 1


def test_closed_connection_is_reconnected(world, emu):
    ep = run_with_fault(world, emu, 2, "close")
    recovered(world, ep)
    assert emu.counters["closed_by_fault"] == 1
    if not world.camera.transport.retransmits:  # a stream link really closes: LinkDown, then a reconnect
        assert world.counters["link_down"] == 1 and world.camera.stats.reconnects >= 1


def test_error_reply_is_retried(world, emu):
    ep = run_with_fault(world, emu, 1, "error", code=0x41)
    recovered(world, ep)
    assert world.counters["camera_error"] == 1 and world.counters["move_retries"] == 1
    assert emu.counters["error_41"] == 1


def test_a_short_freeze_is_waited_out(emu):
    world = make_world(emu)
    try:
        ep = run_with_fault(world, emu, 2, "freeze", count=5)
        recovered(world, ep)
        assert ep.steps[2].obs.frames_waited > WORLD.fresh.skip_frames + 1  # it waited past the frozen frames
    finally:
        world.close()


# ------------------------------------------------------------------------------------ faults that abort

def assert_aborted(world, ep, reason: str, steps_kept: int) -> None:
    assert ep.aborted and ep.outcome == "aborted" and ep.reason == reason
    assert len(ep.steps) == steps_kept  # the unreached step is not in the episode
    assert_verified(world, ep)
    assert world.flat is None  # the pose is unknown until the next reset


def test_a_lasting_freeze_aborts(emu):
    world = make_world(emu)
    try:
        ep = run_with_fault(world, emu, 2, "freeze", count=100_000)
        assert_aborted(world, ep, "frozen_video", 2)
        assert world.counters["video_reopens"] == 1  # it tried a fresh connection before giving up
    finally:
        world.close()


def test_a_camera_that_stops_answering_aborts_in_bounded_time(emu):
    world = make_world(emu)
    try:
        t0 = time.monotonic()
        ep = run_with_fault(world, emu, 1, "drop", count=100_000)
        assert_aborted(world, ep, "camera_timeout", 1)
        assert time.monotonic() - t0 < 15
    finally:
        world.close()


def test_a_link_that_stays_down_aborts(emu):
    world = make_world(emu, "tcp")
    try:
        ep = run_with_fault(world, emu, 3, "close", count=100_000)
        assert_aborted(world, ep, "link_down", 3)
    finally:
        world.close()


def test_no_video_aborts_the_start(emu):
    world = make_world(emu, video=f"http://127.0.0.1:{free_port()}/stream.mjpg")  # nobody serves there
    try:
        with pytest.raises(CameraStuck) as e:
            world.reset(world.grid.flat(START))
        assert e.value.reason == "no_video"
    finally:
        world.close()


def test_the_grabber_reopens_a_video_that_went_away():
    port = free_port()
    cfg = EmulatorConfig(width=160, height=120, fps=30, serial_port=None, tcp_port=None, udp_port=None,
                         http_port=port)
    grabber = Grabber(f"http://127.0.0.1:{port}/stream.mjpg", GrabberConfig(read_timeout_s=1.0))
    try:
        with CameraEmulator(cfg):
            first = grabber.next_frame(-1, 10.0)
        with CameraEmulator(cfg):  # the camera's video server restarts on the same port
            again = grabber.next_frame(first.index, 10.0, time.monotonic())
        assert again.index > first.index
        assert grabber.read_failures >= 1 and grabber.opens >= 2
    finally:
        grabber.close()


# ----------------------------------------------------------------------- what an aborted episode publishes

def test_an_aborted_episode_publishes_its_verified_steps_and_no_outcome(emu):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint]), \
            bus.open_session("client", connect=[endpoint]) as test, \
            bus.open_session("client", connect=[endpoint]) as session:
        learner = bus.declare_alive(test, "ptz", "learner")
        transitions = bus.Inbox(test, bus.transitions_key("ptz", "bridge"), expect=wire.Transitions)
        episodes = bus.Inbox(test, bus.episodes_key("ptz", "bridge"), expect=wire.EpisodeStats)
        stats = bus.Inbox(test, bus.stats_key("ptz", "bridge"), expect=wire.Stats)
        world = make_world(emu)
        bridge = Bridge(ActorConfig(rig="ptz", actor_id="bridge", env="camera"), session, world)
        try:
            deadline = time.monotonic() + 5
            while not bridge.learner_present():
                assert time.monotonic() < deadline, "the bridge never saw the learner"
                time.sleep(0.01)
            ep = run_with_fault(world, emu, 2, "freeze", count=100_000)  # steps 0 and 1 verified, 2 not
            assert ep.aborted
            bridge.record(ep)
            bridge.maybe_publish_stats(force=True)
            got = stats.get(5.0)
            assert got is not None
            assert got.values["aborted_episodes"] == 1 and got.values["aborted/frozen_video"] == 1
            assert got.values["episodes"] == 0 and got.values["successes"] == 0
            # EpisodeStats would have come before these Stats (same session, higher priority): there is none
            assert episodes.drain() == []
            seg = transitions.get(5.0)
            assert seg is not None and seg.real and seg.n_steps == 2
            assert not seg.terminated.any() and not seg.truncated.any()  # neither success nor failure
            expected = np.asarray([ep.start.pose] + [s.obs.pose for s in ep.steps], np.float32)
            assert np.array_equal(seg.poses, expected)
            assert transitions.get(0.3) is None

            emu.reset()  # the camera is back: the next episode is recorded as usual
            ok = run_episode(world, scripted([4, 4, 4]), world.reset(world.grid.flat(START)))
            assert ok.outcome == "failure" and ok.reason == "out_of_range" and len(ok.steps) == 3
            bridge.record(ok)
            outcome = episodes.get(5.0)
            assert outcome is not None and outcome.real and not outcome.success and outcome.steps == 3
            seg = transitions.get(5.0)
            assert seg is not None and seg.n_steps == 3 and seg.terminated[-1]
        finally:
            bridge.close()
            for x in (transitions, episodes, stats):
                x.close()
            learner.undeclare()


# ------------------------------------------------------------------------------- the start of a find episode

def test_start_here_moves_only_a_camera_off_the_grid_or_one_that_moves(emu):
    world = make_world(emu)
    try:
        here = world.grid.flat(START)
        target = world.units[here]
        emu.core.set_pose(*target)
        obs, located, moved = world.start_here()
        assert (obs.flat, located, moved) == (here, target, False)
        assert read_pose_stamp(obs.frame.rgb) == target and emu.counters.get("AbsolutePosition", 0) == 0

        emu.core.set_pose(target[0] + 1, target[1] - 2)  # within the tolerance (2 units): stays where it is
        obs, located, moved = world.start_here()
        assert (obs.flat, obs.units, moved) == (here, (target[0] + 1, target[1] - 2), False)

        emu.core.set_pose(target[0] + 5, target[1])  # off the grid by more than the tolerance: moved there
        obs, located, moved = world.start_here()
        assert (obs.flat, located, moved) == (here, (target[0] + 5, target[1]), True)
        assert read_pose_stamp(obs.frame.rgb) == target and emu.counters["AbsolutePosition"] == 1

        # Someone else moves the camera while the bridge looks: the second inquiry sees it, and the episode
        # starts at the grid pose nearest to where the camera went, reached by a move.
        elsewhere = world.grid.flat((START[0] + 3, START[1] - 2))
        observe = world._observe

        def observe_while_it_moves(*args):
            world._observe = observe  # once
            out = observe(*args)
            emu.core.set_pose(world.units[elsewhere][0] + 3, world.units[elsewhere][1])
            return out

        world._observe = observe_while_it_moves
        emu.core.set_pose(*target)
        obs, located, moved = world.start_here()
        assert (obs.flat, located, moved) == (elsewhere, target, True)
        assert read_pose_stamp(obs.frame.rgb) == world.units[elsewhere]
        assert world.counters["moved_while_located"] == 1 and world.counters["moves_to_grid"] == 2
    finally:
        world.close()


# ------------------------------------------------------------------------ epsilon ceiling and progress line

@pytest.fixture
def bridge_on_bus(emu):
    """A bridge on a router of its own, and a test session beside it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint]), \
            bus.open_session("client", connect=[endpoint]) as test, \
            bus.open_session("client", connect=[endpoint]) as session:
        cfg = ActorConfig(rig="ptz", actor_id="bridge", env="camera", seed=3)
        bridge = Bridge(cfg, session, make_world(emu), BridgeConfig(max_epsilon=0.5))
        try:
            yield bridge, test
        finally:
            bridge.close()


def _weights(bridge, version: int, epsilon: float) -> wire.Weights:
    return wire.Weights.from_state_dict(bridge.policy.net.state_dict(), version=version, run="r", epsilon=epsilon)


def test_epsilon_from_the_bus_above_the_ceiling_is_clamped_counted_and_logged(bridge_on_bus, caplog):
    bridge, _ = bridge_on_bus
    assert bridge.policy.load(_weights(bridge, 3, 1.0))  # what Weights.epsilon carries (learner or not)
    obs = bridge.world.reset(bridge.world.grid.flat(START))
    greedy = bridge.choose_greedy(obs)[0]
    with caplog.at_level(logging.WARNING, logger="services.ptz_bridge.bridge"):
        actions = [bridge.choose_epsilon_greedy(obs)[0] for _ in range(400)]
    # epsilon 0.5: the greedy action 0.5 + 0.5 / 8 = 56 % of the time; at 1.0 it would be 12.5 %
    assert 0.45 < actions.count(greedy) / len(actions) < 0.68
    assert bridge.epsilon() == (0.5, True)
    stats = bridge.stats(0.0)
    assert (stats["epsilon"], stats["epsilon_asked"], stats["max_epsilon"]) == (0.5, 1.0, 0.5)
    assert stats["epsilon_clamped_actions"] == 400 and stats["epsilon_clamped_versions"] == 1
    warnings = [r for r in caplog.records if "above the bridge's ceiling" in r.getMessage()]
    assert len(warnings) == 1  # once per weights version, not once per action

    assert bridge.policy.load(_weights(bridge, 4, 0.2))  # below the ceiling: taken as it is
    bridge.choose_epsilon_greedy(obs)
    assert bridge.epsilon() == (0.2, False) and bridge.epsilon_clamped_actions == 400


def test_the_progress_line_has_the_bridges_figures(bridge_on_bus):
    bridge, test = bridge_on_bus
    out = io.StringIO()
    bridge.progress = ProgressLine("bridge", every_s=0.01, stream=out)
    bridge.policy.load(_weights(bridge, 3, 0.9))
    pub = bus.declare_publisher(test, bus.stats_key("ptz", "learner"))

    def learner_at_update_10() -> bool:  # published until the bridge's subscription has it
        pub.put(wire.Stats(component="learner", values={"updates": 10}).encode())
        return bridge.progress_figures().get("staleness") == 7  # learner updates - acted-with version

    wait_until(learner_at_update_10, 5, "the learner's Stats")
    ep = run_episode(bridge.world, scripted([4, 4, 4]), bridge.world.reset(bridge.world.grid.flat(START)))
    bridge.record(ep)  # out of range after 3 steps: a failure
    wait_until(lambda: bridge.progress.due(), 1, "the progress interval")
    bridge.maybe_publish_stats()
    line = out.getvalue().strip().splitlines()[-1]
    units = bridge.world.obs.units
    for part in ("bridge: env_steps 3", "env_steps/s ", "episodes 1", "success_100 0.0", "epsilon 0.5000",
                 "weights 3", "staleness 7", "epsilon_clamped 0", f"pan {units[0]}", f"tilt {units[1]}"):
        assert part in line, (part, line)

    bridge.greedy_only = True  # find mode (run_find): finds and their success, no epsilon
    assert bridge.find(2)["outcome"] in ("success", "failure")
    figures = bridge.progress_figures()
    assert figures["epsilon"] == "greedy" and figures["finds"] == 1 and "epsilon_clamped" not in figures
    assert figures["find_success_100"] in (0.0, 1.0)
