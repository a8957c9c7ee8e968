"""The actor in-process, on a peer session with no learner: what it would ship waits in its bounded buffer."""

from __future__ import annotations

import numpy as np
import pytest
from netutil import free_port, wait_until
from synthetic import centred_at, make_capture, small_ptz_grid

from facefind_common.envs.env import make_replay_env
from facefind_common.runtime.actor import Actor, ActorConfig
from facefind_common.transport import bus, wire

pytestmark = pytest.mark.timeout(60)


def test_transitions_carry_the_env_face_boxes_frame_by_frame(tmp_path):
    """Sim and replay actors send Transitions.faces (Fig 8 draws them): one row per frame, NaN where the env
    saw no face, equal to the env's info["face"] along the episode."""
    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0),
                        meta_extra={"camera": {"width": 80, "height": 40}})
    cfg = ActorConfig(rig="ptz", actor_id="actor-t", epsilon="1.0", max_episodes=30, seed=3)
    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        actor = Actor(cfg, session, env=make_replay_env(path))
        try:
            actor.run()  # no learner: every segment stays in the buffer
        finally:
            actor.close()
    segments = [wire.decode(p) for p in actor.buffer]
    assert len(segments) >= 30 and all(isinstance(m, wire.Transitions) for m in segments)
    with_face = without_face = 0
    replay = make_replay_env(path)
    for m in segments:
        assert m.faces is not None and m.faces.shape == (len(m.frames), 4)
        for pose, face in zip(m.poses, m.faces, strict=True):
            flat = int(np.argmin([np.abs(np.subtract(p, pose)).sum() for p in replay._poses]))
            _, info = replay.reset(options={"start": flat})
            if info["face"] is None:
                assert np.isnan(face).all()
                without_face += 1
            else:
                np.testing.assert_allclose(face, info["face"], rtol=1e-6)
                with_face += 1
    assert with_face > 0 and without_face > 0  # random actions visit both


def test_policy_follows_a_dueling_learner_and_refuses_other_architectures():
    """`facefind up --set dueling=true`: the actors must act with the dueling head, not refuse it."""
    import torch

    from facefind_common.rl.network import QNetwork
    from facefind_common.runtime.actor import Policy

    torch.manual_seed(0)
    learner_net = QNetwork(dueling=True).eval()
    policy = Policy()
    assert policy.load(wire.Weights.from_state_dict(learner_net.state_dict(), version=7, run="r.0"))
    assert policy.net.dueling and policy.version == 7 and policy.refused == 0
    frames = np.random.default_rng(0).integers(0, 256, (5, 84, 84), dtype=np.uint8)
    with torch.inference_mode():
        expected = learner_net(torch.from_numpy(frames)).numpy()
    np.testing.assert_allclose(policy.q_values(frames), expected, rtol=1e-5, atol=1e-6)
    # and back to the plain head when a (restarted) learner trains that one
    assert policy.load(wire.Weights.from_state_dict(QNetwork().state_dict(), version=8, run="r.1"))
    assert not policy.net.dueling
    foreign = QNetwork(n_actions=4)  # weights of another action space: refused, counted, policy kept
    assert not policy.load(wire.Weights.from_state_dict(foreign.state_dict(), version=9, run="r.2"))
    assert policy.refused == 1 and policy.version == 8


def test_actor_pinned_to_a_checkpoint_acts_with_it_and_ignores_bus_weights(tmp_path):
    """Deployment: `--weights RUN` acts with the trained online network, whatever a learner publishes."""
    import subprocess
    import sys

    import torch

    from facefind_common.rl import checkpoint
    from facefind_common.rl.dqn import DQNConfig, DQNLearner

    torch.manual_seed(3)
    cfg = DQNConfig(dueling=True)
    learner = DQNLearner(cfg)
    learner.updates = 4321
    run = tmp_path / "run"
    checkpoint.save(run / "checkpoint", learner, cfg.to_dict(), {}, np.random.default_rng(0))
    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0))
    actor_cfg = ActorConfig(rig="ptz", actor_id="actor-p", epsilon="0", max_episodes=3, weights=str(run))
    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        actor = Actor(actor_cfg, session, env=make_replay_env(path))
        try:
            assert actor.policy.version == 4321 and actor.policy.net.dueling
            other = wire.Weights.from_state_dict(DQNLearner(DQNConfig()).online.state_dict(), version=9999, run="x.0")
            actor.weights.offer(other)  # what a learner on the bus would hand it
            actor.run()
        finally:
            actor.close()
    assert actor.policy.version == 4321 and actor.weight_swaps == 0
    frames = np.stack([wire.decode(p).frames[0] for p in actor.buffer])
    with torch.inference_mode():
        expected = learner.online(torch.from_numpy(frames)).argmax(1).numpy()
    assert [wire.decode(p).actions[0] for p in actor.buffer] == expected.tolist()  # greedy = the checkpoint's
    for bad, why in ((tmp_path / "nowhere", "no checkpoint"), (path, "")):
        proc = subprocess.run([sys.executable, "-m", "services.actor", "--weights", str(bad)], capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == 2 and "--weights" in proc.stderr and why in proc.stderr.lower()


def test_learner_away_buffer_drops_the_oldest_and_counts(tmp_path):
    """No learner: segments wait in a bounded buffer; when it is full the oldest go, counted."""
    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0))
    cfg = ActorConfig(rig="ptz", actor_id="actor-b", epsilon="1.0", max_episodes=25, buffer_segments=5, seed=2)
    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        actor = Actor(cfg, session, env=make_replay_env(path))
        try:
            actor.run()
        finally:
            actor.close()
    episodes = [wire.decode(p).episode for p in actor.buffer]
    assert len(episodes) == 5 and actor.dropped_segments == 20 and actor.published_segments == 0
    assert episodes == list(range(20, 25))  # the newest five (one segment per episode of <= 20 steps)


def test_actor_asks_for_the_newest_weights_when_the_learner_is_back(tmp_path):
    """A learner away (a partition, a restart) and back: the actor fetches weights/latest at once instead of
    waiting for the next weights put (up to publish_every updates later): the learner here never puts."""
    from facefind_common.rl.network import QNetwork

    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = QNetwork().state_dict()
    with bus.open_session("peer", listen=[endpoint]) as session:
        actor = Actor(ActorConfig(rig="ptz", actor_id="actor-f"), session, env=make_replay_env(path))
        try:
            for version, run in ((3, "away.0"), (7, "away.0")):
                with bus.open_session("peer", connect=[endpoint]) as learner:
                    latest = bus.LatestQueryable(learner, bus.weights_latest_key("ptz"))
                    latest.set(wire.Weights.from_state_dict(state, version=version, run=run).encode())
                    token = bus.declare_alive(learner, "ptz", "learner")

                    def holds(version=version) -> bool:
                        actor.poll_weights()
                        return actor.policy.version == version
                    wait_until(holds, 20, f"the actor fetching version {version}")
                    token.undeclare()
                    latest.close()
                wait_until(lambda: not actor.learner_present(), 10, "the learner's token leaving")
            assert actor.weight_swaps == 2
        finally:
            actor.close()


def test_actor_waits_for_a_learner_after_its_start_up_allowance(tmp_path):
    """Before any learner Stats, an actor stops at its share of learning_starts instead of racing ahead."""
    import threading

    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0))
    cfg = ActorConfig(rig="ptz", actor_id="actor-w", epsilon="1.0", n_actors=4, seed=2)
    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        actor = Actor(cfg, session, env=make_replay_env(path))
        runner = threading.Thread(target=actor.run)
        runner.start()
        try:
            wait_until(lambda: actor.throttled_s > 0.2, 30, "the actor to wait")
            steps = actor.env_steps
            assert steps == actor.initial_allowance == 2000 // 4
            wait_until(lambda: actor.throttled_s > 0.4, 30, "more waiting")
            assert actor.env_steps == steps  # still waiting, no step taken
        finally:
            actor.stop.set()
            runner.join(10)
            actor.close()


def test_evaluator_keeps_the_best_evaluated_weights_across_a_restart(tmp_path):
    """With --best-dir the evaluator writes the weights of its best evaluation so far (success, then fewer
    steps): a worse one leaves the file alone, a better one replaces it, a restarted evaluator keeps it;
    --weights reads it and a resume refuses it (there is no optimiser in it)."""
    from types import SimpleNamespace

    import torch

    from facefind_common.rl import checkpoint as ckpt
    from facefind_common.rl.dqn import DQNConfig, DQNLearner
    from facefind_common.rl.network import QNetwork
    from services.actor.evaluator import Evaluator

    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0))
    best = tmp_path / "run" / "checkpoint" / "best"

    def result(success, steps):
        return SimpleNamespace(success_rate=success, avg_steps=steps, avg_reward=0.0, gap=1.0)

    def offer(evaluator, version, success, steps):
        torch.manual_seed(version)
        assert evaluator.policy.load(wire.Weights.from_state_dict(QNetwork().state_dict(), version=version, run="r.0"))
        evaluator.keep_if_best(result(success, steps))
        return {k: v.clone() for k, v in evaluator.policy.net.state_dict().items()}

    def kept():
        tensors, updates = ckpt.online_weights(best)
        return tensors, updates, ckpt.read(ckpt.checkpoint_path(best))[1]["counters"]["eval"]["success_rate"]

    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        first = Evaluator(session, "ptz", make_replay_env(path), best_dir=best)
        try:
            w100 = offer(first, 100, 0.5, 6.0)
            offer(first, 200, 0.4, 3.0)  # worse success: not kept
            offer(first, 300, 0.5, 7.0)  # same success, more steps: not kept
            tensors, updates, success = kept()
            assert (updates, success) == (100, 0.5)
            assert all(torch.equal(tensors[k], w100[k]) for k in w100)
            w400 = offer(first, 400, 0.5, 5.0)  # same success, fewer steps: kept
            assert kept()[1] == 400
        finally:
            first.close()
        again = Evaluator(session, "ptz", make_replay_env(path), best_dir=best)  # a restarted evaluator
        try:
            offer(again, 500, 0.45, 2.0)
            tensors, updates, _ = kept()
            assert updates == 400 and all(torch.equal(tensors[k], w400[k]) for k in w400)
        finally:
            again.close()
        ckpt.checkpoint_path(best).write_bytes(b"not a checkpoint")  # corrupt: ignored, then replaced
        third = Evaluator(session, "ptz", make_replay_env(path), best_dir=best)
        try:
            assert third.best is None
            offer(third, 600, 0.1, 9.0)
            assert kept()[1] == 600
        finally:
            third.close()
    with pytest.raises(ckpt.CheckpointError, match="cannot resume"):
        ckpt.load(best, DQNLearner(DQNConfig()), DQNConfig().to_dict())


def test_actor_prints_a_progress_line_with_its_key_figures(tmp_path):
    """`docker compose logs` shows what an actor does: steps/s, episodes, success of the last 100, epsilon,
    weights version and, once the learner's Stats reach it, staleness (learner updates - weights version)."""
    import io

    from facefind_common.rl.network import QNetwork

    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0))
    cfg = ActorConfig(rig="ptz", actor_id="actor-g", epsilon="1.0", max_episodes=120, seed=4, progress_every=1e-6)
    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        actor = Actor(cfg, session, env=make_replay_env(path))
        actor.progress.stream = log = io.StringIO()
        try:
            actor.run()  # the interval is ~0: a line on every pass of the loop
            lines = log.getvalue().splitlines()
            assert lines and all(line.startswith("actor-g: env_steps ") for line in lines)
            assert "env_steps/s " in lines[-1] and "success_100 " in lines[-1] and "weights none" in lines[-1]
            assert "staleness" not in log.getvalue()  # no learner has spoken: no staleness to show
            figures = actor.progress_figures()
            assert figures["episodes"] == 120 and figures["epsilon"] == 1.0 and figures["learner"] == "away"
            assert len(actor.recent_success) == 100  # the last 100 of 120 episodes
            assert figures["success_100"] == np.mean(actor.recent_success) and 0 < figures["success_100"] < 1
            # the learner's Stats (on the same session: delivered locally) carry its update count
            assert actor.policy.load(wire.Weights.from_state_dict(QNetwork().state_dict(), version=850, run="r.0"))
            pub = bus.declare_publisher(session, bus.stats_key("ptz", "learner"))
            pub.put(wire.Stats(component="learner", values={"updates": 900}).encode())
            wait_until(lambda: actor.throttled() is not None and actor.learner_updates == 900, 10,
                       "the learner's Stats to arrive")
            assert actor.progress_figures()["staleness"] == 50
            assert "staleness 50" in actor.progress.emit(**actor.progress_figures())
            pub.undeclare()
        finally:
            actor.close()


def test_evaluator_prints_every_evaluation_and_what_it_waits_for(tmp_path):
    """Each evaluation is one log line when it finishes; while idle, a periodic line names the update it
    waits for."""
    import io
    import threading

    from facefind_common.rl.network import QNetwork
    from services.actor.evaluator import Evaluator

    g = small_ptz_grid()
    path = make_capture(tmp_path / "ptz.mcap", g, centred_at((1, 1), scale=1.0))
    with bus.open_session("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]) as session:
        evaluator = Evaluator(session, "ptz", make_replay_env(path), episodes=5, eval_every=5000, persons="0",
                              progress_every=0)  # 0: no periodic line, but evaluations still print
        evaluator.progress.stream = log = io.StringIO()
        try:
            assert evaluator.idle_line()["waiting for update"] == 0 and evaluator.idle_line()["weights"] == "none"
            assert evaluator.policy.load(wire.Weights.from_state_dict(QNetwork().state_dict(), version=5000,
                                                                      run="r.0"))
            evaluator.next_milestone = 10_000
            msg = evaluator.evaluate_now()
            line, = log.getvalue().splitlines()
            assert line.startswith("evaluator: iteration 5000  success ")
            for key in ("steps", "reward", "gap", "persons 0"):
                assert f"  {key}" in line
            assert f"success {msg.success_rate:.4f}" in line or f"success {msg.success_rate:.1f}" in line
            evaluator.progress.every_s = 0.01
            runner = threading.Thread(target=evaluator.run)
            runner.start()
            try:
                wait_until(lambda: "waiting for update 10000" in log.getvalue(), 10, "the idle line")
            finally:
                evaluator.stop.set()
                runner.join(10)
            assert "evaluator: waiting for update 10000  weights 5000  evaluations 1" in log.getvalue()
        finally:
            evaluator.close()
