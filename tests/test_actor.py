"""The actor in-process, on a peer session with no learner: what it would ship waits in its bounded buffer."""

from __future__ import annotations

import numpy as np
import pytest
from netutil import free_port
from synthetic import centred_at, make_capture, small_ptz_grid

from facefind_common import bus, wire
from facefind_common.envs import make_replay_env
from services.actor.actor import Actor, ActorConfig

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

    from facefind_common.network import QNetwork
    from services.actor.actor import Policy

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
