import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from synthetic import centred_at, make_capture, small_arm_grid, small_ptz_grid

from facefind_common.core import oracle
from facefind_common.envs import dataset as ds
from facefind_common.envs.env import is_eval_start, make_replay_env


@pytest.fixture(scope="module")
def arm_capture(tmp_path_factory):
    g = small_arm_grid()
    # Face centred at y index 3, z index 1, theta index 12; visible everywhere but when looking straight down.
    return make_capture(tmp_path_factory.mktemp("cap") / "arm.mcap", g, centred_at((3, 1, 12)),
                        parts_fn=lambda idx, s: 0 if idx[2] < 2 else 1)


@pytest.fixture(scope="module")
def ptz_capture(tmp_path_factory):
    g = small_ptz_grid()
    return make_capture(tmp_path_factory.mktemp("cap") / "ptz.mcap", g, centred_at((4, 4), scale=1.0),
                        scenes=[{"person": 0, "variant": 0}, {"person": 1, "variant": 0}])


def test_replay_env_passes_check_env(arm_capture, ptz_capture):
    for path in (arm_capture, ptz_capture):
        for channel_first in (False, True):
            env = make_replay_env(path, channel_first=channel_first)
            check_env(env, skip_render_check=True)
            assert env.observation_space.shape == ((1, 84, 84) if channel_first else (84, 84, 1))
            assert env.action_space == gym.spaces.Discrete(8)


def test_registered_ids_make_envs(arm_capture):
    env = gym.make("facefind/ArmReplay-v0", dataset=arm_capture)
    obs, info = env.reset(seed=1)
    assert obs.shape == (84, 84, 1) and set(info) >= {"pose", "parts", "face_box", "ratio"}
    with pytest.raises(ds.DatasetError, match="cannot feed"):
        gym.make("facefind/PtzReplay-v0", dataset=arm_capture)


def test_reward_at_tau_counts_as_success(arm_capture):
    env = make_replay_env(arm_capture)
    g = env.grid
    # One theta step (pi/64) below the centre the ratio is exactly TAU; action 5 (+pi/32) moves two steps.
    start = g.flat((3, 1, 9))
    env.reset(options={"start": start})
    _, r, term, trunc, info = env.step(4)  # +pi/32 -> theta index 11, ratio == TAU
    assert g.unflat(int(info["start_id"])) == (3, 1, 11)
    assert info["ratio"] == pytest.approx(0.0625)
    assert (r, term, trunc) == (1.0, True, False)


def test_out_of_range_ends_episode_without_moving(arm_capture):
    env = make_replay_env(arm_capture)
    start = env.grid.flat((0, 0, 5))
    obs0, _ = env.reset(options={"start": start})
    obs, r, term, trunc, info = env.step(1)  # -0.1 m in y from the lowest y
    assert (r, term, trunc, info["out_of_range"]) == (-1.0, True, False, True)
    assert info["start_id"] == start and np.array_equal(obs, obs0)


def test_truncation_after_20_steps_is_not_termination(arm_capture):
    env = make_replay_env(arm_capture)
    env.reset(options={"start": env.grid.flat((3, 0, 2))})
    for t in range(1, 21):
        _, r, term, trunc, _ = env.step(2 if t % 2 else 3)  # z up, z down: never centred
        assert r == -0.05 and not term
        assert trunc == (t == 20)


def test_seed_makes_episodes_reproducible(ptz_capture):
    def rollout(seed):
        env = make_replay_env(ptz_capture)
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        trace = [info["start_id"]]
        for _ in range(10):
            obs, r, term, trunc, info = env.step(int(rng.integers(8)))
            trace.append((info["start_id"], r))
            if term or trunc:
                obs, info = env.reset()
                trace.append(info["start_id"])
        return trace

    assert rollout(7) == rollout(7)
    assert rollout(7) != rollout(8)


def test_start_sets_are_disjoint_visible_not_centred_reachable(arm_capture):
    env = make_replay_env(arm_capture)
    train, held = env.start_ids("train"), env.start_ids("eval")
    assert len(train) > 0 and len(held) > 0 and not set(train) & set(held)
    assert np.all(is_eval_start(held)) and not np.any(is_eval_start(train))
    w = env.world
    for sid in np.concatenate([train, held]):
        s, f = divmod(int(sid), env.grid.size)
        assert w.parts[s, f] and not w.success[s, f] and w.dist[s, f] > 0
    for _ in range(20):
        _, info = env.reset()
        assert not is_eval_start(info["start_id"])


def test_oracle_on_hand_made_grid():
    # Pan/tilt 9x9 with moves of +-1 and +-4 steps per axis and one success pose at the centre:
    # optimal steps per axis for an offset d are f = [0, 1, 2, 2, 1] (3 = 4 - 1; 2 = 1 + 1).
    g = small_ptz_grid(9)
    table = g.neighbour_table(g.action_steps())
    success = np.zeros(g.size, bool)
    success[g.flat((4, 4))] = True
    dist = oracle.distances(table, success)
    f = [0, 1, 2, 2, 1]
    for p in range(9):
        for t in range(9):
            assert dist[g.flat((p, t))] == f[abs(p - 4)] + f[abs(t - 4)], (p, t)


def test_oracle_handles_arm_parity_classes():
    g = small_arm_grid()
    table = g.neighbour_table(g.action_steps())
    success = np.zeros(g.size, bool)
    success[g.flat((2, 0, 4))] = True  # even y, even theta
    dist = oracle.distances(table, success)
    assert dist[g.flat((3, 0, 4))] == oracle.UNREACHABLE  # odd y: y moves 2 steps
    assert dist[g.flat((2, 0, 5))] == oracle.UNREACHABLE  # odd theta: theta moves 2 or 8 steps
    assert dist[g.flat((0, 2, 4))] == 3  # +0.1 m y, then z down twice
    assert dist[g.flat((2, 0, 12))] == 1  # one -pi/8 move


def test_optimality_gap():
    assert oracle.optimality_gap([2, 4], [2, 2]) == 1.5
    with pytest.raises(ValueError):
        oracle.optimality_gap([1], [0])


def test_malformed_and_mismatched_datasets_are_refused(tmp_path, arm_capture):
    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"not really" * 100)
    with pytest.raises(ds.DatasetError, match="unreadable|corrupt|not a facefind"):
        ds.load(bad)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(arm_capture.read_bytes()[:5000])
    with pytest.raises(ds.DatasetError):
        ds.load(truncated)
    with pytest.raises(ds.DatasetError, match="no such"):
        ds.load(tmp_path / "missing.mcap")
    # A grid whose tilt step (0.03 rad) does not fit the PTZ actions (pi/75 = 0.0419 rad).
    from facefind_common.core.grid import Axis, PoseGrid

    odd = PoseGrid("ptz", (Axis("pan", 0, 0.0419, 5, "rad"), Axis("tilt", 0, 0.03, 5, "rad")))
    path = make_capture(tmp_path / "odd.mcap", odd, lambda idx, s: None)
    with pytest.raises(ds.DatasetError, match="does not fit whole grid steps"):
        make_replay_env(path)


def test_load_cache_matches_mcap(arm_capture):
    a = ds.load(arm_capture, use_cache=False)
    b = ds.load(arm_capture)  # writes the cache
    c = ds.load(arm_capture)  # reads it
    for x in (b, c):
        assert np.array_equal(a.states, x.states) and np.array_equal(a.parts, x.parts)
        assert np.array_equal(a.ratio, x.ratio, equal_nan=True)


def test_capture_reuses_a_file_with_the_same_parameters_and_refuses_others(tmp_path):
    from facefind_common.envs.capture import CaptureSpec, capture, parse_persons

    spec = CaptureSpec(rig="ptz", persons=(0,))
    out = tmp_path / "ptz.mcap"
    g = small_ptz_grid()
    make_capture(out, g, centred_at((4, 4)), meta_extra={"params_hash": ds.params_hash(spec.params())})
    before = out.stat().st_mtime_ns
    assert capture(spec, out, progress=False) == out  # same parameters: nothing rendered
    assert out.stat().st_mtime_ns == before
    with pytest.raises(ds.DatasetError, match="other parameters"):
        capture(CaptureSpec(rig="ptz", persons=(1,)), out, progress=False)
    assert parse_persons("0-2,5,1") == (0, 1, 2, 5)
    with pytest.raises(ValueError):
        parse_persons(",")


def test_info_face_is_the_box_as_fractions_of_the_recorded_frame(tmp_path):
    """Actors send info["face"] as Transitions.faces (Fig 8 boxes): pixels over the capture's frame size."""
    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0),
                        meta_extra={"camera": {"width": 80, "height": 40}})
    env = make_replay_env(path)
    _, info = env.reset(options={"start": g.flat((1, 1))})
    assert info["face_box"] == (10, 10, 30, 30)
    assert info["face"] == pytest.approx((10 / 80, 10 / 40, 30 / 80, 30 / 40))
    _, info = env.reset(options={"start": g.flat((8, 8))})  # out of the face's view
    assert info["face_box"] is None and info["face"] is None
    # a capture without a frame size (older or hand-made files) reports no normalised box rather than a wrong one
    _, info = make_replay_env(make_capture(tmp_path / "bare.mcap", g, centred_at((4, 4), scale=1.0))).reset(
        options={"start": g.flat((4, 4))})
    assert info["face_box"] == (10, 10, 30, 30) and info["face"] is None


def test_several_captures_train_as_one(tmp_path):
    """load_all puts the scenes of several captures side by side; the replay env selects across them; a
    (person, variant) in two files, or another grid, is refused."""
    grid = small_ptz_grid()
    a = make_capture(tmp_path / "a.mcap", grid, centred_at((4, 4)), scenes=[{"person": 0, "variant": 0}])
    b = make_capture(tmp_path / "b.mcap", grid, centred_at((2, 6)),
                     scenes=[{"person": 1, "variant": 0}, {"person": 1, "variant": 1}])
    data = ds.load_all([a, b])
    assert data.n_scenes == 3 and [s["person"] for s in data.meta["scenes"]] == [0, 1, 1]
    assert np.array_equal(data.states[1:], ds.load(b).states)
    assert np.array_equal(data.ratio[0], ds.load(a).ratio[0], equal_nan=True)
    env = make_replay_env([a, b], persons=[1], variants=[1])
    assert env.unwrapped.world.scenes == [{"person": 1, "variant": 1}]
    with pytest.raises(ds.DatasetError, match="person 1 variant 0 is in"):
        ds.load_all([b, b])
    other = make_capture(tmp_path / "c.mcap", small_ptz_grid(7), centred_at((3, 3)),
                         scenes=[{"person": 5, "variant": 0}])
    with pytest.raises(ds.DatasetError, match="cannot join"):
        ds.load_all([a, other])
