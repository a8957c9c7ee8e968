import dataclasses
import math
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from facefind_common.envs import testenv
from facefind_common.rl.checkpoint import CheckpointError
from facefind_common.rl.dqn import (
    DQNConfig,
    DQNLearner,
    apex_epsilon,
    linear_epsilon,
    make_replay,
    train,
)
from facefind_common.rl.replay_memory import Batch, Segment

GAMMA = 0.9
TARGET_ROW = torch.tensor([0.1, 0.5, -0.2, 0.0, 0.0, 0.0, 0.0, 0.3])  # Q_target(s', .) for every s'


def learner_with_constant_target(**cfg) -> DQNLearner:
    torch.manual_seed(0)
    # the paper's plain DQN target in fp32 unless a test asks otherwise: the TD arithmetic is checked to 1e-5
    cfg = {"double_dqn": False, "bf16": False, **cfg}
    learner = DQNLearner(DQNConfig(gamma=GAMMA, target_update_period=10_000, max_grad_norm=None, **cfg))
    with torch.no_grad():  # last layer: zero weights, bias = the row -> the same Q-values for every state
        learner.target.head[-1].weight.zero_()
        learner.target.head[-1].bias.copy_(TARGET_ROW)
    return learner


def hand_batch(n_steps=(1, 1, 1), is_weights=(1.0, 1.0, 1.0)) -> Batch:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (6, 84, 84), dtype=np.uint8)
    return Batch(
        obs=frames[:3], next_obs=frames[3:], actions=np.array([0, 1, 7]),
        rewards=np.array([-0.05, 1.0, -0.05], np.float32),
        terminated=np.array([False, True, False]),  # a plain step, a termination (success) ...
        truncated=np.array([False, False, True]),  # ... and a truncation after 20 steps
        n_steps=np.array(n_steps), indices=np.arange(3), stamps=np.arange(3),
        is_weights=np.array(is_weights, np.float32), weights_version=np.full(3, -1),
    )


def test_td_target_bootstraps_on_truncation_but_not_on_termination():
    learner = learner_with_constant_target()
    batch = hand_batch()
    q_all = learner.q_values(batch.obs)
    q_before = q_all[np.arange(3), batch.actions]
    # y = r + gamma * (1 - terminated) * max_a' Q_target(s', a'), max = 0.5
    y = np.array([-0.05 + 0.9 * 0.5, 1.0, -0.05 + 0.9 * 0.5])
    out = learner.update(batch)
    np.testing.assert_allclose(out["td_abs"], np.abs(q_before - y), rtol=1e-5, atol=1e-6)
    assert out["loss"] == pytest.approx(np.mean((q_before - y) ** 2), rel=1e-5)
    assert out["mean_q"] == pytest.approx(q_all.max(axis=1).mean(), rel=1e-5)
    assert learner.updates == 1


def test_n_step_discount_and_importance_weights():
    learner = learner_with_constant_target()
    batch = hand_batch(n_steps=(3, 2, 2), is_weights=(1.0, 0.5, 0.25))
    q_before = learner.q_values(batch.obs)[np.arange(3), batch.actions]
    y = np.array([-0.05 + 0.9**3 * 0.5, 1.0, -0.05 + 0.9**2 * 0.5])
    out = learner.update(batch)
    assert out["loss"] == pytest.approx(np.mean(np.array([1.0, 0.5, 0.25]) * (q_before - y) ** 2), rel=1e-5)


def test_double_dqn_rates_the_online_argmax_with_the_target_net():
    learner = learner_with_constant_target(double_dqn=True)
    batch = hand_batch()
    q_before = learner.q_values(batch.obs)[np.arange(3), batch.actions]
    best = learner.q_values(batch.next_obs).argmax(axis=1)
    boot = TARGET_ROW.numpy()[best]
    y = np.array([-0.05 + 0.9 * boot[0], 1.0, -0.05 + 0.9 * boot[2]])
    out = learner.update(batch)
    np.testing.assert_allclose(out["td_abs"], np.abs(q_before - y), rtol=1e-5, atol=1e-6)


def test_huber_loss_option():
    learner = learner_with_constant_target(loss="huber")
    batch = hand_batch()
    batch.rewards[:] = [5.0, 1.0, -3.0]  # large errors: the linear part matters
    q_before = learner.q_values(batch.obs)[np.arange(3), batch.actions]
    y = batch.rewards + np.array([0.9 * 0.5, 0.0, 0.9 * 0.5])
    d = np.abs(q_before - y)
    huber = np.where(d <= 1, 0.5 * d**2, d - 0.5)
    assert learner.update(batch)["loss"] == pytest.approx(huber.mean(), rel=1e-5)


def test_target_network_syncs_every_k_updates_only():
    learner = DQNLearner(DQNConfig(target_update_period=3))
    batch = hand_batch()
    for i in range(1, 7):
        learner.update(batch)
        same = all(torch.equal(a, b) for a, b in zip(learner.online.state_dict().values(),
                                                     learner.target.state_dict().values(), strict=True))
        assert same == (i % 3 == 0), f"after update {i}"


def test_batch_from_replay_gives_the_hand_computed_discounts():
    replay = make_replay(DQNConfig(gamma=GAMMA, replay_size=20))
    frames = np.zeros((3, 84, 84), np.uint8)
    replay.add_segment(Segment(frames, [0, 1], [-0.05, 1.0], [False, True], [False, False]))
    replay.add_segment(Segment(frames, [0, 1], [-0.05, -0.05], [False, False], [False, True]))
    b = replay.sample(64, np.random.default_rng(0))
    expected = np.where(b.terminated, 0.0, GAMMA)
    np.testing.assert_allclose(b.discount(GAMMA), expected)
    assert b.terminated.any() and b.truncated.any()
    assert not np.any(b.terminated & b.truncated)


def test_act_is_greedy_and_takes_env_layouts():
    learner = DQNLearner(DQNConfig())
    obs = np.random.default_rng(0).integers(0, 256, (4, 84, 84, 1), dtype=np.uint8)
    a = learner.act(obs)
    assert a.shape == (4,) and a.dtype == np.int64
    np.testing.assert_array_equal(a, learner.q_values(obs).argmax(axis=1))
    np.testing.assert_array_equal(learner.act(obs.reshape(4, 1, 84, 84)), a)


def test_epsilon_schedules():
    cfg = DQNConfig(eps_start=1.0, eps_end=0.1, eps_decay_steps=100)
    assert linear_epsilon(0, cfg) == 1.0
    assert linear_epsilon(50, cfg) == pytest.approx(0.55)
    assert linear_epsilon(100, cfg) == linear_epsilon(10**6, cfg) == pytest.approx(0.1)
    assert apex_epsilon(0, 8) == pytest.approx(0.4)
    assert apex_epsilon(7, 8) == pytest.approx(0.4**8)
    assert apex_epsilon(3, 8) == pytest.approx(0.4 ** (1 + 7 * 3 / 7))
    assert apex_epsilon(0, 1) == 0.4
    with pytest.raises(ValueError):
        apex_epsilon(8, 8)


def test_config_validation_and_dict_round_trip():
    cfg = DQNConfig(n_step=3, prioritized=True)
    assert DQNConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="loss"):
        DQNConfig(loss="l1")
    with pytest.raises(ValueError, match="unknown"):
        DQNConfig.from_dict({**cfg.to_dict(), "learning_rate": 1})
    assert "RESUME_MUTABLE" not in cfg.to_dict()


# ---- the test env and the loop ---------------------------------------------------------------------------

def test_corridor_env_follows_the_env_contract():
    env = gym.make(testenv.ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    u = env.unwrapped
    assert env.observation_space.shape == (84, 84, 1) and env.action_space.n == 8
    assert gym.make(testenv.ENV_ID, channel_first=True).observation_space.shape == (1, 84, 84)
    train_ids, eval_ids = u.start_ids("train"), u.start_ids("eval")
    assert len(np.intersect1d(train_ids, eval_ids)) == 0 and len(eval_ids) > 0
    assert [u.oracle_steps(s) for s in (0, 5, 9, u.goal)] == [2, 1, 2, 0]
    obs, info = env.reset(seed=0, options={"start": 9})
    obs, r, term, trunc, info = env.step(0)  # +1 from the last cell: out of range
    assert (r, term, trunc, info["success"]) == (-1.0, True, False, False)
    env.reset(options={"start": 2})
    obs, r, term, trunc, info = env.step(5)  # +4: 2 -> 6, the goal
    assert (r, term, info["success"]) == (1.0, True, True)
    env.reset(options={"start": 2})
    for i in range(20):  # +1, -1, ... never reaches the goal: truncated at 20, not terminated
        obs, r, term, trunc, info = env.step(i % 2)
    assert (r, term, trunc) == (-0.05, False, True)


def greedy_eval(learner, env) -> dict:
    u = env.unwrapped
    ids = np.concatenate([u.start_ids("train"), u.start_ids("eval")])
    success = optimal = 0
    for s in ids:
        obs, _ = u.reset(options={"start": int(s)})
        steps = 0
        for steps in range(1, 21):  # noqa: B007 (steps is read after the loop)
            obs, _, term, trunc, info = u.step(int(learner.act(obs[None])[0]))
            if term or trunc:
                break
        success += info["success"]
        optimal += info["success"] and steps == u.oracle_steps(int(s))
    return {"success": success / len(ids), "optimal": optimal / len(ids)}


FAST = dict(total_env_steps=450, learning_starts=100, update_every=1, batch_size=16, lr=1e-3, gamma=0.9,
            target_update_period=50, eps_decay_steps=300, replay_size=5_000, eval_every_updates=10**9,
            progress_every_steps=50, torch_threads=1)


# The paper's plain DQN target in fp32, and today's defaults (double DQN, bf16 where native). With 350
# updates every start reaches the goal in both; the share of shortest paths varies with the arithmetic
# (measured: 1.0 plain fp32; 0.78-0.89 with double DQN and / or bf16), so the bar on it is the paper's row's.
@pytest.mark.parametrize("arithmetic,min_optimal", [({"double_dqn": False, "bf16": False}, 0.8), ({}, 0.5)],
                         ids=["paper-dqn-fp32", "defaults"])
def test_dqn_learns_the_corridor(arithmetic, min_optimal):
    env = gym.make(testenv.ENV_ID)
    progress = []
    t0 = time.perf_counter()
    result = train(env, DQNConfig(**FAST, **arithmetic), eval_fn=lambda learner: greedy_eval(learner, env),
                   on_progress=progress.append)
    elapsed = time.perf_counter() - t0
    final = result.evals[-1]
    assert final["success"] == 1.0, result.evals
    assert final["optimal"] >= min_optimal, result.evals
    # one update per env step once the replay holds learning_starts transitions (whole episodes)
    assert 300 < result.stats["updates"] <= FAST["total_env_steps"] - FAST["learning_starts"] + 1
    assert progress and progress[-1]["env_steps"] == FAST["total_env_steps"]
    print(f"corridor: {result.stats['updates']} updates in {elapsed:.1f} s, final eval {final}")


def test_train_resumes_counters_and_refuses_an_incompatible_config(tmp_path):
    env = gym.make(testenv.ENV_ID)
    small = {**FAST, "total_env_steps": 60, "learning_starts": 20, "update_every": 4}
    cfg = DQNConfig(**small)
    first = train(env, cfg, checkpoint_dir=tmp_path)
    assert first.stats["env_steps"] == 60
    longer = dataclasses.replace(cfg, total_env_steps=100)
    second = train(env, longer, checkpoint_dir=tmp_path, resume=True)
    assert second.stats["env_steps"] == 100
    assert second.stats["episodes"] > first.stats["episodes"]
    assert second.learner.updates > first.learner.updates  # continued from the saved count
    with pytest.raises(CheckpointError, match="gamma"):
        train(env, dataclasses.replace(longer, gamma=0.5), checkpoint_dir=tmp_path, resume=True)


def test_progress_stats_are_finite_once_learning():
    env = gym.make(testenv.ENV_ID)
    seen = []
    train(env, DQNConfig(**{**FAST, "total_env_steps": 80, "learning_starts": 30}), on_progress=seen.append)
    last = seen[-1]
    assert math.isfinite(last["loss"]) and math.isfinite(last["mean_q"]) and last["replay_size"] > 0


def test_stop_ends_the_run_early_with_a_final_eval_and_checkpoint(tmp_path):
    env = gym.make(testenv.ENV_ID)
    seen = []
    result = train(env, DQNConfig(**FAST), eval_fn=lambda learner: {"success": 0.0},
                   on_progress=seen.append, checkpoint_dir=tmp_path, stop=lambda: len(seen) >= 3)
    assert result.stats["env_steps"] == 3 * FAST["progress_every_steps"] < FAST["total_env_steps"]
    assert result.evals and (tmp_path / "checkpoint.safetensors").exists()


def test_best_evaluation_weights_are_kept_beside_the_latest(tmp_path):
    """The curves are not monotone: checkpoint/best holds the weights of the best eval (success, then steps),
    also across a resume, and `--weights` can load it."""
    from facefind_common.rl import checkpoint as ckpt

    env = gym.make(testenv.ENV_ID)
    scores = [0.2, 0.9] + [0.5] * 40
    used: list[tuple[float, dict]] = []

    def eval_fn(learner):
        s = scores[len(used)]
        used.append((s, {k: v.clone() for k, v in learner.online.state_dict().items()}))
        return {"success_rate": s, "avg_steps": 5.0}

    def kept() -> float:
        return ckpt.read(ckpt.checkpoint_path(tmp_path / "best"))[1]["counters"]["eval"]["success_rate"]

    cfg = DQNConfig(**{**FAST, "eval_every_updates": 10, "total_env_steps": FAST["learning_starts"] + 20})
    train(env, cfg, eval_fn=eval_fn, checkpoint_dir=tmp_path)
    assert len(used) >= 2 and kept() == 0.9
    best, _ = ckpt.online_weights(tmp_path / "best")
    for k, v in used[1][1].items():
        assert torch.equal(best[k], v)
    # resumed (the replay refills first): the 0.9 kept before the resume is not replaced by lower scores
    n = len(used)
    train(env, dataclasses.replace(cfg, total_env_steps=FAST["learning_starts"] + 200), eval_fn=eval_fn,
          checkpoint_dir=tmp_path, resume=True)
    assert len(used) > n + 1
    assert kept() == 0.9
    for k, v in used[1][1].items():
        assert torch.equal(ckpt.online_weights(tmp_path / "best")[0][k], v)


# ---- speed flags and devices -------------------------------------------------------------------------------

def test_bf16_update_changes_weights_and_keeps_fp32_master_weights():
    torch.manual_seed(0)
    fp32, bf16 = DQNLearner(DQNConfig()), DQNLearner(DQNConfig(bf16=True))
    bf16.online.load_state_dict(fp32.online.state_dict())
    bf16.sync_target()
    fp32.sync_target()
    before = {k: v.clone() for k, v in bf16.online.state_dict().items()}
    batch = hand_batch()
    a, b = fp32.update(batch), bf16.update(batch)
    assert all(p.dtype == torch.float32 for p in bf16.online.parameters())
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in bf16.online.parameters())
    for state in bf16.optimizer.state.values():
        assert state["exp_avg"].dtype == state["exp_avg_sq"].dtype == torch.float32
    changed = [k for k, v in bf16.online.state_dict().items() if not torch.equal(v, before[k])]
    assert len(changed) == len(before)  # every weight and bias moved
    assert b["td_abs"].dtype == np.float32 and np.isfinite(b["loss"])
    # the same step as fp32 up to bfloat16 rounding (8 mantissa bits) of the Q-values
    assert b["loss"] == pytest.approx(a["loss"], rel=0.05, abs=1e-3)
    np.testing.assert_allclose(b["td_abs"], a["td_abs"], rtol=0.05, atol=5e-3)
    # acting stays fp32: the bf16 learner's greedy Q-values equal a plain fp32 net's with its weights
    twin = DQNLearner(DQNConfig())
    twin.online.load_state_dict(bf16.online.state_dict())
    np.testing.assert_allclose(bf16.q_values(batch.obs), twin.q_values(batch.obs), rtol=1e-5, atol=1e-6)


def test_bf16_runs_the_convolutions_and_keeps_the_fully_connected_layers_in_fp32():
    torch.manual_seed(0)
    net = DQNLearner(DQNConfig()).online
    obs = torch.from_numpy(hand_batch().obs)
    with torch.autocast("cpu", torch.bfloat16):
        q = net(obs)
        features = net.features_16bit(obs.reshape(-1, 1, 84, 84))
    assert features.dtype == torch.bfloat16 and q.dtype == torch.float32
    # the Q-values are the fp32 FC 256 and output layer applied to the bf16 conv features, nothing rounded after
    torch.testing.assert_close(q, net.head(features.float()), rtol=1e-6, atol=1e-7)


def test_channels_last_flag_changes_the_layout_not_the_values():
    torch.manual_seed(0)
    nhwc, nchw = DQNLearner(DQNConfig()), DQNLearner(DQNConfig(channels_last=False))
    nchw.online.load_state_dict(nhwc.online.state_dict())
    conv = nhwc.online.features[2].weight  # conv 2: 32 input channels (conv 1's single one is both layouts)
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    assert nchw.online.features[2].weight.is_contiguous()
    obs = hand_batch().obs
    np.testing.assert_allclose(nhwc.q_values(obs), nchw.q_values(obs), rtol=1e-4, atol=1e-5)
    assert nhwc.fingerprint == nchw.fingerprint


def test_fused_adam_is_the_same_update_as_foreach_adam(tmp_path):
    torch.manual_seed(0)
    fused, foreach = DQNLearner(DQNConfig()), DQNLearner(DQNConfig(fused_adam=False))
    assert fused.optimizer.param_groups[0]["fused"] and not foreach.optimizer.param_groups[0]["fused"]
    foreach.online.load_state_dict(fused.online.state_dict())
    foreach.sync_target()
    fused.sync_target()
    batch = hand_batch()
    for _ in range(20):
        a, b = fused.update(batch), foreach.update(batch)
    assert a["loss"] == pytest.approx(b["loss"], rel=1e-4)
    for (k, v), w in zip(fused.online.state_dict().items(), foreach.online.state_dict().values(), strict=True):
        torch.testing.assert_close(v, w, rtol=1e-4, atol=1e-6, msg=k)
    # a checkpoint of either kernel resumes under the other (the live config picks the kernel), and the
    # channels_last conv weights get their Adam state in their own layout, so the next step agrees too
    from facefind_common.rl import checkpoint as ckpt

    ckpt.save(tmp_path, fused, DQNConfig().to_dict(), {"env_steps": 0, "episodes": 0}, np.random.default_rng(0))
    resumed = DQNLearner(DQNConfig(fused_adam=False))
    ckpt.load(tmp_path, resumed, DQNConfig(fused_adam=False).to_dict(), DQNConfig.RESUME_MUTABLE)
    assert not resumed.optimizer.param_groups[0]["fused"]
    back = DQNLearner(DQNConfig())
    ckpt.load(tmp_path, back, DQNConfig().to_dict(), DQNConfig.RESUME_MUTABLE)
    assert back.optimizer.param_groups[0]["fused"]
    assert back.optimizer.state[back.online.features[2].weight]["exp_avg"].is_contiguous(
        memory_format=torch.channels_last)
    fused.update(batch), resumed.update(batch), back.update(batch)
    for k, v in fused.online.state_dict().items():
        torch.testing.assert_close(back.online.state_dict()[k], v, rtol=1e-5, atol=1e-7, msg=k)
        torch.testing.assert_close(resumed.online.state_dict()[k], v, rtol=1e-4, atol=1e-6, msg=k)


def test_speed_flags_may_change_on_resume_but_the_batch_may_not(tmp_path):
    env = gym.make(testenv.ENV_ID)
    small = DQNConfig(**{**FAST, "total_env_steps": 60, "learning_starts": 20, "update_every": 4})
    fast = dataclasses.replace(small, bf16=True, channels_last=False)
    first = train(env, fast, checkpoint_dir=tmp_path)
    saved = {k: v.clone() for k, v in first.learner.online.state_dict().items()}
    plain = dataclasses.replace(small, total_env_steps=100)  # fp32, channels_last
    second = train(env, plain, checkpoint_dir=tmp_path, resume=True)
    assert second.learner.updates > first.learner.updates
    assert second.learner.online.features[2].weight.is_contiguous(memory_format=torch.channels_last)
    # the resumed learner started from the bf16 run's weights: same values before its own updates
    from facefind_common.rl import checkpoint as ckpt

    resumed = DQNLearner(dataclasses.replace(plain, total_env_steps=60))
    first_only = tmp_path / "first"
    ckpt.save(first_only, first.learner, fast.to_dict(), {"env_steps": 60, "episodes": 0}, np.random.default_rng(0))
    ckpt.load(first_only, resumed, plain.to_dict(), DQNConfig.RESUME_MUTABLE, np.random.default_rng(0))
    for k, v in saved.items():
        assert torch.equal(resumed.online.state_dict()[k], v)
    with pytest.raises(CheckpointError, match="batch_size"):
        train(env, dataclasses.replace(plain, batch_size=64), checkpoint_dir=tmp_path, resume=True)


def test_batch_128_every_4_steps_draws_the_same_samples_per_env_step():
    env = gym.make(testenv.ENV_ID)
    steps, starts = 300, 100
    counts = {}
    for batch, every in ((32, 1), (128, 4)):
        cfg = DQNConfig(**{**FAST, "total_env_steps": steps, "learning_starts": starts, "batch_size": batch,
                           "update_every": every})
        r = train(env, cfg)
        counts[batch] = r.stats["updates"] * batch
    # both draw 32 samples per env step after the warm-up (within one update of rounding)
    assert abs(counts[32] - counts[128]) <= 128
    assert counts[32] == pytest.approx(32 * (steps - starts), rel=0.1)


def test_the_learner_replay_ratio_follows_batch_over_update_every():
    from services.learner.learner import parse_args

    assert parse_args([]).replay_ratio == 32.0
    cfg = parse_args(["--set", "batch_size=128", "--set", "update_every=4"])
    assert cfg.replay_ratio == 32.0 and cfg.dqn.batch_size == 128
    assert parse_args(["--set", "update_every=2"]).replay_ratio == 16.0
    assert parse_args(["--replay-ratio", "8", "--set", "batch_size=128"]).replay_ratio == 8.0  # explicit wins
    assert parse_args(["--device", "cpu"]).device == "cpu"


def _missing_device() -> str:
    if not torch.cuda.is_available():
        return "cuda"
    if not torch.backends.mps.is_available():
        return "mps"
    pytest.skip("every device type is present")


def test_an_unavailable_device_is_refused_with_exit_2(capsys):
    import argparse

    from facefind_common.rl import train as train_cli
    from facefind_common.rl.dqn import DeviceUnavailable, resolve_device
    from facefind_common.runtime.actor import parse_args as actor_args
    from services.learner.learner import parse_args

    missing = _missing_device()
    for name in (missing, "tpu", "bogus:x"):
        with pytest.raises(DeviceUnavailable, match="device"):
            resolve_device(name)
        for parse in (parse_args, actor_args):  # the learner; the actor and evaluator
            with pytest.raises(SystemExit) as e:
                parse(["--device", name])
            assert e.value.code == 2
            assert "--device" in capsys.readouterr().err
    assert resolve_device("cpu") == torch.device("cpu")
    assert actor_args(["--device", "cpu"])[0].device == "cpu"
    # facefind train refuses before it renders a capture or makes a run folder
    assert train_cli.run(argparse.Namespace(device=missing)) == 2
    assert missing in capsys.readouterr().err
    with pytest.raises(DeviceUnavailable):
        DQNLearner(DQNConfig(), missing)


def test_bf16_auto_resolves_by_the_machine_and_an_explicit_choice_wins():
    from facefind_common.rl.dqn import native_bf16
    from facefind_common.rl.train import parse_overrides

    cpu = torch.device("cpu")
    assert DQNConfig().bf16 is None and DQNLearner(DQNConfig()).bf16 == native_bf16(cpu)
    assert DQNLearner(DQNConfig(bf16=False)).bf16 is False and DQNLearner(DQNConfig(bf16=True)).bf16 is True
    assert native_bf16(torch.device("cuda")) is False  # unmeasured on GPUs: auto stays fp32 there
    assert parse_overrides(["bf16=auto"]) == {"bf16": None} == parse_overrides(["bf16=none"])
    assert parse_overrides(["bf16=true", "fused_adam=false"]) == {"bf16": True, "fused_adam": False}
    with pytest.raises(ValueError, match="expected true/false/auto"):
        parse_overrides(["bf16=maybe"])
    with pytest.raises(ValueError, match="expected true/false, got 'auto'"):  # a plain bool has no auto
        parse_overrides(["double_dqn=auto"])
