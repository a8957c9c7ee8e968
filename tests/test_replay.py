import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from facefind_common.rl.replay_memory import ReplayBuffer, Segment, SegmentBuilder, SegmentError, SumTree


def tagged_segment(seg_id: int, t: int, end: str = "terminated", shape=(84, 84)) -> Segment:
    """Frames carry (segment id, step) in two pixels, so a sample says where its frames came from."""
    frames = np.zeros((t + 1, *shape), np.uint8)
    frames[:, 0, 0] = seg_id % 256
    frames[:, 0, 1] = np.arange(t + 1)
    last = np.eye(1, t, t - 1, dtype=bool)[0]
    return Segment(frames, np.arange(t) % 8, (seg_id * 100 + np.arange(t)).astype(np.float32),
                   terminated=last & (end == "terminated"), truncated=last & (end == "truncated"))


def sampled_tags(b):
    return tuple(x.astype(np.int64) for x in (b.obs[:, 0, 0], b.obs[:, 0, 1], b.next_obs[:, 0, 0],
                                              b.next_obs[:, 0, 1]))


def test_one_segment_round_trip():
    rb = ReplayBuffer(100)
    assert rb.add_segment(tagged_segment(3, 5)) == 5
    assert len(rb) == 5
    b = rb.sample(200, np.random.default_rng(0))
    seg, step, next_seg, next_step = sampled_tags(b)
    assert np.all(seg == 3) and np.all(next_seg == 3) and np.all(next_step == step + 1)
    np.testing.assert_array_equal(b.actions, step % 8)
    np.testing.assert_array_equal(b.rewards, 300 + step)
    np.testing.assert_array_equal(b.terminated, step == 4)
    assert set(step) == {0, 1, 2, 3, 4}
    assert b.obs.dtype == np.uint8 and b.obs.shape == (200, 84, 84)
    np.testing.assert_array_equal(b.is_weights, 1.0)


def test_memory_is_one_frame_per_slot():
    rb = ReplayBuffer(1000)
    assert 1000 * 84 * 84 <= rb.nbytes < 1000 * (84 * 84 + 64)
    assert ReplayBuffer(1000, prioritized=True).nbytes < 1000 * (84 * 84 + 64 + 32)


@settings(max_examples=25, deadline=None)
@given(lengths=st.lists(st.integers(1, 9), min_size=1, max_size=40), capacity=st.integers(10, 40),
       n_step=st.integers(1, 3))
def test_wraparound_never_pairs_an_overwritten_frame(lengths, capacity, n_step):
    rb = ReplayBuffer(capacity, n_step=n_step, gamma=1.0, frame_shape=(1, 2))  # tiny frames: fast
    expected = set()  # (segment id, step) of transitions whose frames are all still in the ring
    written = []  # global slot index of every (segment, step) frame
    g = 0
    for seg_id, t in enumerate(lengths):
        rb.add_segment(tagged_segment(seg_id, t, shape=(1, 2)))
        written.append((seg_id, t, g))
        g += t + 1
    for seg_id, t, start in written:
        for step in range(t):
            if start + step >= g - capacity:  # its first frame survived, so its later frames did too
                expected.add((seg_id % 256, step))
    assert len(rb) == len(expected)
    b = rb.sample(4000, np.random.default_rng(0))
    seg, step, next_seg, next_step = sampled_tags(b)
    n = np.array([min(n_step, lengths[s] - k) for s, k in zip(seg, step, strict=True)])
    assert np.all(next_seg == seg), "next_obs from another segment: an overwritten frame was paired"
    np.testing.assert_array_equal(next_step, step + n)
    np.testing.assert_array_equal(b.n_steps, n)
    assert set(zip(seg.tolist(), step.tolist(), strict=True)) == expected


def test_n_step_returns_at_termination_truncation_and_open_ends():
    frames = np.arange(5, dtype=np.uint8)[:, None, None] * np.ones((1, 84, 84), np.uint8)
    rewards = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    for end in ("terminated", "truncated", "open"):
        rb = ReplayBuffer(10, n_step=3, gamma=0.5)
        last = np.array([0, 0, 0, 1], bool)
        rb.add_segment(Segment(frames, np.zeros(4, int), rewards, last & (end == "terminated"),
                               last & (end == "truncated")))
        b = rb.sample(400, np.random.default_rng(1))
        first = b.obs[:, 0, 0]
        for t, ret, n in [(0, 1 + 0.5 * 2 + 0.25 * 3, 3), (1, 2 + 0.5 * 3 + 0.25 * 4, 3), (2, 3 + 0.5 * 4, 2),
                          (3, 4.0, 1)]:
            sel = first == t
            assert sel.any()
            np.testing.assert_allclose(b.rewards[sel], ret)
            np.testing.assert_array_equal(b.n_steps[sel], n)
            np.testing.assert_array_equal(b.next_obs[sel, 0, 0], t + n)
            reaches_end = t + n == 4
            np.testing.assert_array_equal(b.terminated[sel], reaches_end and end == "terminated")
            np.testing.assert_array_equal(b.truncated[sel], reaches_end and end == "truncated")
            expected_discount = 0.0 if (reaches_end and end == "terminated") else 0.5 ** n
            np.testing.assert_allclose(b.discount(0.5)[sel], expected_discount)


def test_add_single_transitions_builds_the_same_segments():
    seg = tagged_segment(7, 4, end="truncated")
    rb = ReplayBuffer(20)
    for t in range(4):
        rb.add(seg.frames[t], int(seg.actions[t]), float(seg.rewards[t]), seg.frames[t + 1],
               bool(seg.terminated[t]), bool(seg.truncated[t]))
    assert len(rb) == 4  # flushed at truncation
    ref = ReplayBuffer(20)
    ref.add_segment(seg)
    for name in ("frames", "actions", "returns", "terminated", "truncated", "valid", "n_steps"):
        np.testing.assert_array_equal(getattr(rb, name), getattr(ref, name), err_msg=name)


def test_add_stages_until_episode_end_and_a_discontinuity_starts_a_new_segment():
    a, b = tagged_segment(1, 3), tagged_segment(2, 3)
    rb = ReplayBuffer(20)
    rb.add(a.frames[0], 0, 0.0, a.frames[1], False, False)
    rb.add(a.frames[1], 1, 0.0, a.frames[2], False, False)
    assert len(rb) == 0  # staged
    rb.add(b.frames[0], 2, 0.0, b.frames[1], False, False)  # obs is not the last next_obs
    assert len(rb) == 2
    rb.flush()
    assert len(rb) == 3
    batch = rb.sample(300, np.random.default_rng(0))
    seg, step, next_seg, next_step = sampled_tags(batch)
    assert np.all(seg == next_seg) and np.all(next_step == step + 1)


def test_segment_builder_cuts_long_episodes_and_continues_from_the_cut_frame():
    frames = [np.full((84, 84), i, np.uint8) for i in range(8)]
    builder = SegmentBuilder(max_len=3)
    builder.start(frames[0])
    segs = [builder.step(0, -0.05, frames[i + 1], i == 6, False, weights_version=i) for i in range(7)]
    out = [s for s in segs if s is not None]
    assert [len(s) for s in out] == [3, 3, 1]
    assert [int(s.frames[0, 0, 0]) for s in out] == [0, 3, 6]
    assert out[-1].terminated[-1] and not out[0].terminated.any()
    np.testing.assert_array_equal(out[1].weights_version, [3, 4, 5])


@pytest.mark.parametrize("change, message", [
    (dict(frames=np.zeros((4, 84, 84), np.float32)), "uint8"),
    (dict(frames=np.zeros((3, 84, 84), np.uint8)), "frames must be"),
    (dict(actions=np.array([0, 8, 1])), "actions"),
    (dict(rewards=np.array([0.0, np.nan, 0.0])), "finite"),
    (dict(terminated=np.array([True, False, False])), "last step"),
    (dict(truncated=np.array([False, False])), "truncated must have shape"),
    (dict(priorities=np.array([1.0, -1.0, 0.0])), "priorities"),
])
def test_malformed_segments_are_refused_with_a_reason(change, message):
    good = dict(frames=np.zeros((4, 84, 84), np.uint8), actions=np.array([0, 1, 2]), rewards=np.zeros(3),
                terminated=np.zeros(3, bool), truncated=np.zeros(3, bool))
    rb = ReplayBuffer(20, prioritized=True)
    with pytest.raises(SegmentError, match=message):
        rb.add_segment(Segment(**{**good, **change}))
    assert len(rb) == 0 and rb.slots_written == 0


def test_segment_longer_than_capacity_and_empty_sampling_are_refused():
    rb = ReplayBuffer(5)
    with pytest.raises(SegmentError, match="capacity"):
        rb.add_segment(tagged_segment(0, 5))
    with pytest.raises(ValueError, match="no transitions"):
        rb.sample(4, np.random.default_rng(0))


def test_sum_tree_prefix_search_matches_cumsum():
    rng = np.random.default_rng(0)
    tree = SumTree(13)
    values = rng.random(13)
    values[[2, 7]] = 0.0
    tree.set(np.arange(13), values)
    assert tree.total == pytest.approx(values.sum())
    u = rng.random(1000) * values.sum()
    np.testing.assert_array_equal(tree.find(u), np.searchsorted(np.cumsum(values), u, side="right"))
    tree.set(np.array([4, 4]), np.array([5.0, 5.0]))  # repeated index
    assert tree.total == pytest.approx(values.sum() - values[4] + 5.0)


def test_prioritized_sampling_is_proportional_and_weights_correct():
    rb = ReplayBuffer(20, prioritized=True, alpha=1.0, priority_eps=0.0)
    seg = tagged_segment(0, 4)
    seg.priorities = np.array([1.0, 2.0, 3.0, 4.0])  # supplied by the actor
    rb.add_segment(seg)
    b = rb.sample(20_000, np.random.default_rng(0), beta=0.5)
    step = b.obs[:, 0, 1]
    freq = np.bincount(step, minlength=4) / len(step)
    np.testing.assert_allclose(freq, [0.1, 0.2, 0.3, 0.4], atol=0.01)
    probs = np.array([0.1, 0.2, 0.3, 0.4])
    w = (4 * probs) ** -0.5
    np.testing.assert_allclose(b.is_weights, (w / w.max())[step], rtol=1e-5)


def test_priority_updates_apply_and_stale_or_bad_ones_are_dropped_and_counted():
    rb = ReplayBuffer(12, prioritized=True, alpha=1.0, priority_eps=0.0)
    rb.add_segment(tagged_segment(0, 5))  # slots 0..5, transitions at 0..4
    idx = np.arange(5)
    stamps = rb.stamps[idx].copy()  # what a Batch sampled now would carry
    assert rb.update_priorities(idx, np.array([10.0, 0, 0, 0, 0]), stamps) == 5
    b = rb.sample(200, np.random.default_rng(0))
    assert np.all(b.obs[:, 0, 1] == 0)  # all mass on step 0
    rb.add_segment(tagged_segment(1, 8))  # slots 6..11 and 0..2: slots 0-2 now hold other transitions
    assert rb.update_priorities(idx, np.ones(5), stamps) == 2  # only slots 3, 4 still hold those
    assert rb.dropped_priority_updates == 3
    assert rb.update_priorities(np.array([3, 4, 5]), np.array([np.nan, -1.0, 1.0])) == 0  # 5: no transition
    assert rb.dropped_priority_updates == 6


def test_prioritized_wraparound_keeps_invalid_slots_unsampled():
    rb = ReplayBuffer(17, prioritized=True)
    rng = np.random.default_rng(0)
    for i in range(30):
        rb.add_segment(tagged_segment(i, int(rng.integers(1, 7))))
    b = rb.sample(3000, rng)
    seg, step, next_seg, next_step = sampled_tags(b)
    assert np.all(rb.valid[b.indices])
    assert np.all(seg == next_seg) and np.all(next_step == step + 1)
