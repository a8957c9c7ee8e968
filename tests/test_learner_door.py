"""What a sender holding an allowed identity can do to the learner: the attacks of docs/security.md, each
refused at the learner's door (services/learner/door.py) or absorbed by a guard, while learning goes on."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from netutil import free_port, wait_until

from facefind_common.rl import checkpoint as ckpt
from facefind_common.rl.dqn import DQNConfig, linear_epsilon
from facefind_common.rl.network import QNetwork
from facefind_common.rl.replay_memory import Segment
from facefind_common.transport import bus, wire
from services.learner.door import Door, DoorConfig, priority_bound, value_problem
from services.learner.learner import Learner, LearnerConfig

pytestmark = pytest.mark.timeout(120)


def segment(t: int, seed: int, *, actor: str = "actor-0", action: int | None = None, reward: float = -0.05,
            last: float | None = None, terminated: bool = False) -> wire.Transitions:
    """t steps of reward `reward` (the last one `last` if given), truncated at the end unless `terminated`."""
    rng = np.random.default_rng(seed)
    actions = np.full(t, action, np.uint8) if action is not None else rng.integers(0, 8, t, dtype=np.uint8)
    rewards = np.full(t, reward, np.float32)
    rewards[-1] = rewards[-1] if last is None else last
    return wire.Transitions(
        rig="arm", actor=actor, episode=seed, frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8),
        actions=actions, rewards=rewards,
        terminated=np.r_[np.zeros(t - 1, bool), terminated], truncated=np.r_[np.zeros(t - 1, bool), not terminated],
        weights_version=np.zeros(t, np.int64))


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def session(endpoint):
    """The learner's side of the bus: a router session on `endpoint`, as in tests/test_learner.py."""
    with bus.open_session("router", listen=[endpoint]) as s:
        yield s


def small(tmp_path, name: str, **door) -> LearnerConfig:
    return LearnerConfig(rig="arm", run_dir=tmp_path / name, dqn=DQNConfig(learning_starts=40, torch_threads=1),
                         door=DoorConfig(**door))


def test_only_the_mdps_values_pass_the_door():
    bound = priority_bound(DQNConfig().gamma)
    ok = segment(20, 0)
    assert value_problem(ok, 8, bound) is None
    assert value_problem(segment(5, 1, last=1.0, terminated=True), 8, bound) is None  # a success
    assert value_problem(segment(5, 2, last=-1.0, terminated=True), 8, bound) is None  # out of range
    for reward in (1e9, 3e38, 0.5, -0.0501, 0.0):
        assert value_problem(segment(5, 3, reward=reward), 8, bound) == "reward_out_of_range", reward
    assert value_problem(segment(5, 4, last=1.0), 8, bound) == "reward_inconsistent"  # a success that goes on
    assert value_problem(segment(5, 5, reward=1.0, terminated=True), 8, bound) == "reward_inconsistent"
    assert value_problem(segment(5, 6, terminated=True), 8, bound) == "reward_inconsistent"  # -0.05 that ends
    assert value_problem(segment(5, 6, action=7), 4, bound) == "action_out_of_range"
    assert value_problem(segment(65, 8), 8, bound) == "segment_too_long"  # the wire allows 1000; episodes have 20
    for priorities in (np.full(5, 3e38, np.float32), np.full(5, bound * 1.01, np.float32)):
        prio = segment(5, 7)
        prio.priorities = priorities
        assert value_problem(prio, 8, bound) == "priority_out_of_range"


def test_a_sender_cycling_source_keys_is_bounded_by_the_total_bucket():
    """The actor identity may publish under any actor* key, and each new key starts with a full bucket: the
    total bucket (total_sources sources' worth) bounds them all together."""
    door = Door(DoorConfig(source_rate=10.0, burst_s=10.0, total_sources=2.0))  # 100 per source, 200 in all
    t0 = time.monotonic()
    reasons = [door.take(f"actor-{i}", 20) for i in range(30)]
    elapsed = time.monotonic() - t0
    admitted = 20 * reasons.count(None)
    assert 200 <= admitted <= 200 + 20 * elapsed + 20 and reasons[-1] == "over_total"
    assert door.take("actor-0", 100) == "over_quota"  # its own bucket had 80 left


def test_a_payload_too_large_for_a_segment_is_dropped_before_it_is_copied():
    """Issue table row 6 (the learner's side): 50 MB payloads on a transitions key are dropped in Zenoh's
    callback by their size, before the inbox (4096 entries) could hold 200 GB of them."""
    door = Door()
    key = bus.transitions_key("arm", "actor-evil")
    assert not door.admits_key(key, 50 * 2**20)
    assert door.admits_key(key, len(segment(64, 0).encode()))  # the longest valid segment fits
    assert door.refused["actor-evil"] == {"too_large": 1}
    long_id = "actor-" + "x" * 58  # the longest id a key chunk may have
    door.refuse(long_id, "priority_out_of_range")
    door.admit(long_id, 20)
    wire.Stats(component="learner", values=door.stats(128)).encode()  # its keys fit the wire's 64 characters


def test_reward_1e9_segments_are_refused_and_the_greedy_policy_is_what_honest_data_alone_makes(tmp_path, session):
    """Issue table row 1: 40 segments of action 3 with reward 1e9 made the greedy action 3 on every probe
    frame. Now they are refused and counted by source, and the learner learns exactly what it learns from the
    honest segments alone (same seed): same weights, same greedy action on 64 probe frames."""
    probes = np.random.default_rng(99).integers(0, 256, (64, 84, 84), dtype=np.uint8)
    honest = [segment(20, seed) for seed in range(4)]
    attack = [segment(20, 100 + i, actor="actor-0", action=3, reward=1e9) for i in range(40)]
    greedy, weights = [], []
    for name, stream in (("honest", honest), ("attacked", [*attack[:20], *honest, *attack[20:]])):
        learner = Learner(small(tmp_path, name), session)
        try:
            for msg in stream:
                learner.ingest(msg, "actor-evil" if msg.episode >= 100 else "actor-0")
            for _ in range(6):
                learner.update()
            greedy.append(learner.dqn.act(probes))
            weights.append({k: v.clone() for k, v in learner.dqn.online.state_dict().items()})
            values = learner.stats(1.0, 0, 0)
        finally:
            learner.close()
    assert values["refused/reward_out_of_range"] == 40
    wire.Stats(component="learner", values=values).encode()  # every figure fits the wire's Stats
    assert values["source/actor-evil/refused/reward_out_of_range"] == 40
    assert values["source/actor-evil/admitted"] == 0 and values["source/actor-0/admitted"] == 80
    assert values["env_steps"] == 80 and values["updates"] == 6
    assert np.array_equal(greedy[0], greedy[1])
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_reward_3e38_is_refused_and_a_nan_update_is_skipped_so_weights_checkpoints_and_restarts_stay_good(
        tmp_path, session):
    """Issue table row 2: reward 3e38 (a finite float32) turned the weights NaN, the learner died publishing
    them and the checkpoint it had saved made every restart die. Now: refused at the door; an update that
    does meet such a reward (put into the replay behind the door's back) is skipped and counted, the weights
    stay as they were and finite, a non-finite checkpoint never replaces the last good one, non-finite
    weights are not published, and a restart resumes."""
    cfg = small(tmp_path, "run")
    learner = Learner(cfg, session)
    try:
        assert not learner.ingest(segment(20, 0, reward=3e38), "actor-evil")
        assert learner.refused["reward_out_of_range"] == 1 and len(learner.replay) == 0
        for seed in range(3):  # honest data, a few good updates, a checkpoint
            assert learner.ingest(segment(20, seed), "actor-0")
        for _ in range(2):
            learner.update()
        learner.publish_weights()
        learner.save()
        good_file = ckpt.checkpoint_path(cfg.run_dir / "checkpoint").read_bytes()
        before = {k: v.clone() for k, v in learner.dqn.online.state_dict().items()}

        # The forced NaN update: a replay holding nothing but the 3e38 reward.
        learner.replay = type(learner.replay)(1000, gamma=cfg.dqn.gamma)
        poison = segment(20, 1, reward=3e38)
        learner.replay.add_segment(Segment(poison.frames, poison.actions, poison.rewards, poison.terminated,
                                           poison.truncated))
        for _ in range(3):
            learner.update()
        assert learner.dqn.skipped == {"nonfinite_loss": 3} and learner.dqn.updates == 2
        after = learner.dqn.online.state_dict()
        assert all(torch.equal(before[k], after[k]) for k in before)
        assert not ckpt.nonfinite(after) and not ckpt.nonfinite(learner.dqn.target.state_dict())
        values = learner.stats(1.0, 0, 0)
        assert values["skipped/nonfinite_loss"] == 3 and np.isfinite(values["loss"])

        # Had the weights gone NaN all the same: no checkpoint over the good one, nothing published, the
        # last published weights back.
        with torch.no_grad():
            next(learner.dqn.online.parameters()).fill_(float("nan"))
        learner.save()
        assert ckpt.checkpoint_path(cfg.run_dir / "checkpoint").read_bytes() == good_file
        version = learner.published_version
        learner.publish_weights()
        assert learner.published_version == version
        assert learner.guard == {"checkpoint_refused": 1, "weights_unpublished": 1, "weights_restored": 1}
        assert not ckpt.nonfinite(learner.dqn.online.state_dict())
        with pytest.raises(ckpt.NonFiniteCheckpoint):
            ckpt.write(tmp_path / "other", {"w": torch.tensor([1.0, float("inf")])}, {})
        assert not ckpt.checkpoint_path(tmp_path / "other").exists()
    finally:
        learner.close()
    again = Learner(cfg, session)  # a restart resumes from the last good checkpoint
    try:
        assert again.dqn.updates == 2 and again.counters["incarnation"] == 1
        assert not ckpt.nonfinite(again.dqn.online.state_dict())
        again.publish_weights()
        assert again.published_version == 2
    finally:
        again.close()


def test_a_one_source_flood_is_bounded_by_its_bucket_and_epsilon_counts_only_admitted_steps(tmp_path, session,
                                                                                            endpoint):
    """Issue table row 5: one source sent 225,000 transitions in 12 s, all admitted and counted as env steps
    (epsilon fell to its floor). Now each source key has a token bucket; over it, segments are dropped and
    counted (in Zenoh's callback once the bucket is empty), and env_steps counts what was admitted."""
    rate = 20.0  # transitions/s; a bucket holds rate * burst_s = 100 (the honest source's 80 fit)
    # no credit cap here (the next test has it): the buckets alone
    learner = Learner(small(tmp_path, "run", source_rate=rate, burst_s=5.0, credit_margin=None), session)
    t0 = time.monotonic()
    flood_n, flood_t = 300, 20  # 6000 transitions as fast as the link takes them
    try:
        with bus.open_session("client", connect=[endpoint]) as attacker:
            flood = bus.declare_publisher(attacker, bus.transitions_key("arm", "actor-flood"))
            honest = bus.declare_publisher(attacker, bus.transitions_key("arm", "actor-0"))
            assert bus.wait_for_subscribers(flood, 10) and bus.wait_for_subscribers(honest, 10)
            payload = segment(flood_t, 0, actor="actor-flood").encode()
            for i in range(flood_n):
                flood.put(payload)
                if i % 75 == 0:
                    honest.put(segment(20, i).encode())

            def accounted() -> bool:
                learner.drain(0.05)
                d = learner.door
                return (d.admitted.get("actor-flood", 0) // flood_t + sum(d.refused.get("actor-flood", {}).values())
                        == flood_n and d.admitted.get("actor-0", 0) == 80)
            wait_until(accounted, 90, "every flood segment admitted or refused")
            flood.undeclare()
            honest.undeclare()
        elapsed = time.monotonic() - t0
        values = learner.stats(1.0, 0, 0)
    finally:
        learner.close()
    admitted = values["source/actor-flood/admitted"]
    assert 0 < admitted <= 100 + rate * elapsed, (admitted, elapsed)
    refused = {k.rsplit("/", 1)[-1]: v for k, v in values.items() if k.startswith("source/actor-flood/refused/")}
    assert sum(refused.values()) == flood_n - admitted // flood_t and refused["over_quota"] > 0
    assert values["source/actor-0/admitted"] == 80  # the honest source has its own bucket
    assert values["env_steps"] == values["inserted"] == admitted + 80
    assert linear_epsilon(values["env_steps"], DQNConfig()) > 0.5  # not run down to its floor by the flood


def test_the_learner_admits_no_more_than_it_can_use_so_epsilon_keeps_its_pace(tmp_path, session):
    """The flood of the soak test, within its quota (500 transitions/s of 20-step segments), still ran
    env_steps 30 times past the learner's updates in a minute. The credit cap: no more than the learner's
    wanted_transitions (what its Stats tell the actors) plus a margin, whatever the source; updates add
    credit as they use the replay."""
    learner = Learner(small(tmp_path, "run", credit_margin=60), session)
    try:
        limit = learner.wanted_transitions() + 60  # learning_starts 40 + 400 updates ahead + 60 = 500
        admitted = [learner.ingest(segment(20, seed), "actor-flood") for seed in range(30)]
        assert admitted.count(True) * 20 == limit == learner.inserted == learner.counters["env_steps"]
        assert learner.refused["not_wanted"] == 5 and not learner.door.credit_open
        assert not learner.door.admits_key(bus.transitions_key("arm", "actor-flood"), 1000)  # dropped unread
        for _ in range(20):  # each update uses one transition (ratio 32, batch 32): 20 more are wanted
            learner.update()
        learner.drain(0.0)
        assert learner.door.credit_open and learner.ingest(segment(20, 99), "actor-0")
        assert not learner.ingest(segment(20, 100), "actor-0")
    finally:
        learner.close()
    assert linear_epsilon(learner.counters["env_steps"], DQNConfig()) > 0.9


def test_a_query_flood_on_weights_latest_gets_small_replies_and_bounded_full_answers(session, endpoint):
    """Issue table row 7: 4,253 full 3.5 MB replies to a few-byte query flood in 10 s. Now a querier that has
    the current version gets a small "not modified"; full answers are limited per querier and in total."""
    limits = bus.AnswerLimits(per_querier_rate=0.5, per_querier_burst=2, total_rate=1.0, total_burst=5)
    weights = wire.Weights.from_state_dict(QNetwork().state_dict(), version=100, run="run.0")
    with bus.WeightsPublisher(session, "arm", limits) as publisher, \
            bus.open_session("client", connect=[endpoint]) as querier, \
            bus.open_session("client", connect=[endpoint]) as joiner:
        publisher.publish(weights)
        latest = bus.fetch_latest_weights(querier, "arm", timeout=5)
        assert latest is not None and latest.version == 100
        for _ in range(20):  # a client that has them: nothing newer, and no 3.5 MB
            assert bus.fetch_latest_weights(querier, "arm", timeout=5, have=latest) is None
        assert publisher.latest_counts["not_modified"] == 20
        t0 = time.monotonic()
        sizes = []
        for i in range(30):  # the flood: the same querier id, then a new id for each query
            params = "id=flooder" if i < 15 else f"id=flooder-{i}"
            for reply in querier.get(f"{bus.weights_latest_key('arm')}?{params}", timeout=5):
                sizes.append(len((reply.ok or reply.err).payload.to_bytes()))
        elapsed = time.monotonic() - t0
        counts = publisher.latest_counts
        full = [s for s in sizes if s > 1000]
        assert len(sizes) == 30 and all(s < 64 for s in sizes if s <= 1000)
        # per querier: its burst + rate * time; all together: the total burst + rate * time
        assert len(full) <= 2 + 0.5 * elapsed + 5 + 1.0 * elapsed, (len(full), elapsed)
        assert counts["rate_limited"] == 30 - len(full) > 0
        assert counts["full"] == 1 + len(full)
        # the flood spent only the flooder's own bucket and the total's refill: a joiner gets through
        wait_until(lambda: bus.fetch_latest_weights(joiner, "arm", timeout=5) is not None, 20, "a joiner's answer")


def test_source_rate_flag():
    from services.learner.learner import parse_args

    assert parse_args([]).door == DoorConfig()
    assert parse_args(["--source-rate", "100"]).door.source_rate == 100.0
    assert parse_args(["--source-rate", "0"]).door.source_rate == 0.0  # no quota
    with pytest.raises(SystemExit):
        parse_args(["--source-rate", "-1"])
