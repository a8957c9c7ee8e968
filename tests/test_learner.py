"""The learner in-process on a loopback session: what its weights tell the actors."""

from __future__ import annotations

import numpy as np
import pytest
from netutil import free_port

from facefind_common.rl.dqn import DQNConfig, linear_epsilon
from facefind_common.runtime.actor import ActorConfig, Policy, epsilon_for
from facefind_common.transport import bus, wire
from services.learner.learner import Learner, LearnerConfig

pytestmark = pytest.mark.timeout(60)


def segment(t: int, seed: int) -> wire.Transitions:
    rng = np.random.default_rng(seed)
    return wire.Transitions(
        rig="arm", actor="actor-0", episode=seed, frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, 8, t, dtype=np.uint8), rewards=np.full(t, -0.05, np.float32),
        terminated=np.zeros(t, bool), truncated=np.r_[np.zeros(t - 1, bool), True],
        weights_version=np.zeros(t, np.int64))


def test_weights_carry_the_learners_epsilon_and_linear_actors_follow_it(tmp_path):
    """A linear-schedule actor explores as facefind train does: by the env steps the learner has taken in,
    with the learner's own --set eps_* values (which the actors never see)."""
    dqn = DQNConfig(eps_start=0.9, eps_end=0.2, eps_decay_steps=100)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint]) as router, \
            bus.open_session("client", connect=[endpoint]) as actor_side:
        learner = Learner(LearnerConfig(rig="arm", run_dir=tmp_path / "run", dqn=dqn), router)
        try:
            policy, linear, fixed = Policy(), ActorConfig(rig="arm"), ActorConfig(rig="arm", epsilon="0.3")
            assert epsilon_for(linear, policy) == DQNConfig().eps_start  # no weights yet: the default start
            seen = []
            for seed in range(4):
                learner.ingest(segment(20, seed))  # 20 env steps each
                learner.publish_weights()
                weights = bus.fetch_latest_weights(actor_side, "arm", timeout=5)
                assert weights is not None and policy.load(weights)
                seen.append(epsilon_for(linear, policy))
                assert epsilon_for(fixed, policy) == 0.3  # a fixed epsilon ignores the schedule
        finally:
            learner.close()
    assert seen == pytest.approx([linear_epsilon(20 * (i + 1), dqn) for i in range(4)])
    assert seen[0] > seen[-1] >= dqn.eps_end


def test_weights_without_a_schedule_fall_back_to_trains_default_by_version():
    """Weights from a file (--weights) carry no epsilon: the default schedule at the env steps that many
    updates stand for in facefind train (learning_starts first, then one update per step)."""
    from facefind_common.rl.network import QNetwork

    d = DQNConfig()
    policy = Policy()
    assert policy.load(wire.Weights.from_state_dict(QNetwork().state_dict(), version=3000, run="file"))
    assert epsilon_for(ActorConfig(rig="arm"), policy) == pytest.approx(linear_epsilon(3000 + d.learning_starts, d))


def test_learner_checkpoints_by_time_in_the_background_and_prints_its_progress(tmp_path, capsys):
    """--checkpoint-every-s writes checkpoints while it learns (on the writer thread), --progress-every
    prints one line with the figures an operator needs; a restarted learner resumes from the newest."""
    from facefind_common.rl import checkpoint as ckpt

    dqn = DQNConfig(learning_starts=40, torch_threads=1)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = LearnerConfig(rig="arm", run_dir=tmp_path / "run", dqn=dqn, max_updates=32, checkpoint_every_s=1e-3,
                        progress_every=1e-3)
    with bus.open_session("router", listen=[endpoint]) as session:
        learner = Learner(cfg, session)
        try:
            for seed in range(4):
                learner.ingest(segment(20, seed))  # 80 transitions: 40 past the warm-up earn 40 updates
            learner.run()
        finally:
            learner.close()
        assert learner.dqn.updates == 32  # 8 updates a round
        assert learner.writer.written >= 1  # by time, in the background, before the final save
        assert ckpt.read(ckpt.checkpoint_path(tmp_path / "run" / "checkpoint"))[1]["counters"]["updates"] == 32
        line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("learner: updates")][-1]
        for key in ("updates/s", "replay", "ratio", "loss", "mean_q", "epsilon", "weights"):
            assert f" {key} " in line, line
        again = Learner(LearnerConfig(rig="arm", run_dir=tmp_path / "run", dqn=dqn), session)
        try:
            assert again.dqn.updates == 32 and again.counters["incarnation"] == 1
        finally:
            again.close()


def test_learner_checkpoint_flags():
    from services.learner.learner import parse_args

    cfg = parse_args(["--checkpoint-every", "2000", "--checkpoint-every-s", "30", "--progress-every", "10"])
    assert (cfg.checkpoint_every, cfg.checkpoint_every_s, cfg.progress_every) == (2000, 30.0, 10.0)
    assert parse_args([]).checkpoint_every_s == 60.0
    with pytest.raises(SystemExit):
        parse_args(["--checkpoint-every-s", "0"])


def test_learner_resumes_a_checkpoint_from_older_defaults_as_it_was_unless_its_command_line_says(tmp_path):
    import torch

    from facefind_common.rl import checkpoint as ckpt
    from facefind_common.rl.dqn import DQNLearner
    from services.learner.learner import parse_args

    old = DQNConfig(target_update_period=500, double_dqn=False, batch_size=64)  # not today's defaults
    torch.manual_seed(0)
    ckpt.save(tmp_path / "checkpoint", DQNLearner(old), old.to_dict(), {"env_steps": 5}, np.random.default_rng())
    cfg = parse_args(["--run-dir", str(tmp_path)])
    assert (cfg.dqn.target_update_period, cfg.dqn.double_dqn, cfg.dqn.batch_size) == (500, False, 64)
    assert cfg.replay_ratio == 64.0  # the default ratio follows the adopted batch (batch / update_every)
    cfg = parse_args(["--run-dir", str(tmp_path), "--set", "target_update_period=250", "--replay-ratio", "32"])
    assert (cfg.dqn.target_update_period, cfg.dqn.double_dqn, cfg.replay_ratio) == (250, False, 32.0)
    assert parse_args(["--run-dir", str(tmp_path / "fresh")]).dqn == DQNConfig()  # no checkpoint: as asked


def test_learner_init_starts_online_and_target_from_the_given_weights_but_a_resume_wins(tmp_path):
    """--init (fine-tuning through facefind up): both networks start from the weights given; a run folder
    with a checkpoint resumes from it instead."""
    import torch

    from facefind_common.rl import checkpoint as ckpt
    from facefind_common.rl.pretrained import resolve_weights
    from services.learner.learner import parse_args

    assert parse_args(["--init", "pretrained:ptz"]).init == "pretrained:ptz"
    shipped = ckpt.online_weights(resolve_weights("pretrained:ptz"))[0]
    dqn = DQNConfig(torch_threads=1)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint]) as session:
        learner = Learner(LearnerConfig(rig="ptz", run_dir=tmp_path / "run", dqn=dqn, init="pretrained:ptz"),
                          session)
        try:
            for name, value in shipped.items():
                assert torch.equal(learner.dqn.online.state_dict()[name], value.float()), name
                assert torch.equal(learner.dqn.target.state_dict()[name], value.float()), name
            with torch.no_grad():
                for p in learner.dqn.online.parameters():
                    p.add_(1.0)  # what a checkpoint holds after some learning
            ckpt.save(tmp_path / "run" / "checkpoint", learner.dqn, dqn.to_dict(), learner.counters, learner.rng)
            saved = {k: v.clone() for k, v in learner.dqn.online.state_dict().items()}
        finally:
            learner.close()
        again = Learner(LearnerConfig(rig="ptz", run_dir=tmp_path / "run", dqn=dqn, init="pretrained:ptz"), session)
        try:  # the checkpoint is what resumes, not a second --init
            assert again.counters["incarnation"] == 1
            for name, value in saved.items():
                assert torch.equal(again.dqn.online.state_dict()[name], value), name
        finally:
            again.close()
