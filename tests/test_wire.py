"""Wire format: round trips, every rejection reason, bounded allocation, JSON Schemas, and fuzzing."""

from __future__ import annotations

import math
import time
import tracemalloc

import jsonschema
import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from facefind_common.transport import wire
from facefind_common.transport.wire import (
    MAX_T,
    SCHEMAS,
    Control,
    DecodeCounter,
    EpisodeStats,
    EvalResult,
    Message,
    Stats,
    Transitions,
    Weights,
    WireError,
    decode,
    jsonable,
)

TS = 1_700_000_000_000_000_000
VALIDATORS = {t: jsonschema.Draft202012Validator(s) for t, s in SCHEMAS.items()}


def make_transitions(t: int = 20, seed: int = 0, **overrides) -> Transitions:
    rng = np.random.default_rng(seed)
    fields = dict(
        rig="arm", actor="actor-0", run="run-1", episode=7, first_step=0,
        frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, 8, t, dtype=np.uint8),
        rewards=np.full(t, -0.05, np.float32),
        terminated=np.r_[np.zeros(t - 1, bool), True], truncated=np.zeros(t, bool),
        weights_version=np.full(t, 3, np.int64),
        priorities=rng.random(t, dtype=np.float32), poses=rng.random((t + 1, 3), dtype=np.float32),
        real=False, n_actions=8, ts=TS,
    )
    fields.update(overrides)
    return Transitions(**fields)


def small_net() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Conv2d(1, 4, 8, 4), torch.nn.ReLU(), torch.nn.Flatten(),
                               torch.nn.Linear(4 * 20 * 20, 8))


def samples() -> list[Message]:
    """One valid message per type, with and without optional fields."""
    return [
        make_transitions(),
        make_transitions(t=1, priorities=None, poses=None, run=None, terminated=np.zeros(1, bool)),
        EpisodeStats(rig="ptz", actor="ptz-cam", episode=2, steps=20, episode_return=-1.0, success=False,
                     epsilon=0.1, weights_version=-1, start_pose=(0.1, -0.2), env_steps_per_s=55.0, ts=TS),
        _weights(TS),
        Stats(component="learner", values={"loss": 0.5, "steps": 10, "ok": True, "phase": "warmup",
                                           "grad/norm": float("nan")}, ts=TS),
        EvalResult(iteration=100, avg_steps=5.5, avg_reward=0.7, success_rate=0.9, optimality_gap=1.5,
                   n_episodes=50, q_values=np.arange(16, dtype=np.float32).reshape(2, 8), ts=TS),
        EvalResult(iteration=0, avg_steps=20, avg_reward=-1, success_rate=0, optimality_gap=0, n_episodes=1,
                   ts=TS),
        Control(command="checkpoint", args={"path": "runs/x.pt"}, ts=TS),
        Control(command="stop", ts=TS),
    ]


def _weights(ts: int, dtype: str = "float16") -> Weights:
    w = Weights.from_state_dict(small_net().state_dict(), version=4, run="run-1", dtype=dtype)
    w.ts = ts
    return w


def assert_same(a: Message, b: Message) -> None:
    assert type(a) is type(b)
    assert a.ts == b.ts
    for name in a.FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), name
        elif isinstance(x, dict):
            assert x.keys() == y.keys(), name
            for k in x:
                assert x[k] == y[k] or (isinstance(x[k], float) and math.isnan(x[k]) and math.isnan(y[k])), k
        else:
            assert x == y, name


def allocation_peak(fn) -> int:
    """Peak bytes Python allocated while fn ran, above what was allocated before."""
    started = not tracemalloc.is_tracing()
    if started:
        tracemalloc.start()
    tracemalloc.reset_peak()
    base, _ = tracemalloc.get_traced_memory()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        if started:
            tracemalloc.stop()


def raw(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def repack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


# ---------------------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    payload = msg.encode()
    back = decode(payload)
    assert_same(msg, back)
    assert back.encode() == payload  # canonical: same message, same bytes
    assert_same(type(msg).decode(payload), msg)


def test_transitions_views_and_dtypes():
    m = decode(make_transitions(t=5).encode())
    assert m.n_steps == 5 and m.obs.shape == (5, 84, 84) and m.next_obs.shape == (5, 84, 84)
    assert np.array_equal(m.obs[1:], m.next_obs[:-1])
    assert m.actions.dtype == np.uint8 and m.rewards.dtype == np.float32 and m.terminated.dtype == bool
    assert not m.frames.flags.writeable  # a zero-copy view of the payload; copy before writing


def test_encode_casts_exactly_or_refuses():
    m = make_transitions(t=4, actions=np.array([0, 7, 3, 1], np.int64), rewards=[0.5, -1, 1, 0],
                         weights_version=[1, 1, 2, 2])
    back = decode(m.encode())
    assert back.actions.tolist() == [0, 7, 3, 1] and back.rewards.dtype == np.float32
    with pytest.raises(WireError, match="out_of_range"):  # 300 would wrap to 44 in uint8
        make_transitions(t=4, actions=np.array([0, 300, 3, 1])).encode()
    with pytest.raises(WireError, match="non_finite"):
        make_transitions(t=4, rewards=np.array([0, np.nan, 0, 0])).encode()


def test_int8_actions_accepted_and_normalised():
    d = raw(make_transitions(t=3))
    d["actions"] = {"dtype": "int8", "shape": [3], "data": np.array([1, 2, 7], np.int8).tobytes()}
    m = decode(repack(d))
    assert m.actions.dtype == np.uint8 and m.actions.tolist() == [1, 2, 7]


def test_ts_is_stamped_at_encode_when_zero():
    before = time.time_ns()
    m = decode(Control(command="pause").encode())
    assert before <= m.ts <= time.time_ns()


def test_weights_load_into_the_network_fp32_and_fp16():
    net = small_net()
    for dtype, tol in (("float32", 0.0), ("float16", 1e-3)):
        w = decode(Weights.from_state_dict(net.state_dict(), version=9, run="r", dtype=dtype).encode())
        assert w.arch == wire.arch_fingerprint(net.state_dict())
        other = torch.nn.Sequential(torch.nn.Conv2d(1, 4, 8, 4), torch.nn.ReLU(), torch.nn.Flatten(),
                                    torch.nn.Linear(4 * 20 * 20, 8))
        other.load_state_dict(w.state_dict())
        for a, b in zip(net.parameters(), other.parameters(), strict=True):
            assert torch.allclose(a, b, atol=tol, rtol=tol)


def test_weights_refuses_nan_and_integer_tensors():
    sd = small_net().state_dict()
    sd["0.bias"][0] = float("nan")
    with pytest.raises(WireError, match="non_finite"):
        Weights.from_state_dict(sd, version=1, run="r").encode()
    with pytest.raises(WireError, match="bad_weights"):
        Weights.from_state_dict({"steps": torch.zeros(3, dtype=torch.int64)}, version=1, run="r")


def test_weights_epsilon_is_optional_and_bounded():
    """The learner's schedule epsilon travels when set, is absent (None) otherwise, and must lie in [0, 1]."""
    sd = small_net().state_dict()
    assert decode(Weights.from_state_dict(sd, version=1, run="r").encode()).epsilon is None
    assert decode(Weights.from_state_dict(sd, version=1, run="r", epsilon=0.25).encode()).epsilon == 0.25
    for bad, code in ((1.5, "out_of_range"), (float("nan"), "non_finite"), (-0.1, "out_of_range")):
        with pytest.raises(WireError, match=code):
            decode(Weights.from_state_dict(sd, version=1, run="r", epsilon=bad).encode())


def test_arch_fingerprint_depends_on_layout_only():
    a, b = small_net().state_dict(), small_net().state_dict()
    b["0.bias"] += 1
    assert wire.arch_fingerprint(a) == wire.arch_fingerprint(b)
    b["extra"] = torch.zeros(2)
    assert wire.arch_fingerprint(a) != wire.arch_fingerprint(b)


# ---------------------------------------------------------------------------------------------------------
# Rejections: each reason, with the payload that provokes it


def _with(msg: Message, **changes) -> bytes:
    d = raw(msg)
    for k, v in changes.items():
        if v is _DELETE:
            del d[k]
        else:
            d[k] = v
    return repack(d)


_DELETE = object()


def _array(a: np.ndarray, dtype: str | None = None, shape: list | None = None) -> dict:
    return {"dtype": dtype or a.dtype.name, "shape": shape if shape is not None else list(a.shape),
            "data": a.tobytes()}


def _safetensors(header: bytes, body: bytes) -> bytes:
    return len(header).to_bytes(8, "little") + header + body


T3 = make_transitions(t=3)
REJECTIONS = {
    "too_large: payload": ("too_large", lambda: b"\x00" * (wire.MAX_MESSAGE_BYTES + 1)),
    "too_large: long array": ("too_large", lambda: msgpack.packb([0] * 65)),
    "too_large: containers": ("too_large", lambda: msgpack.packb([[]] * 60 + [{}] * 4)),
    "not_msgpack: garbage": ("not_msgpack", lambda: b"\xc1\xc1\xc1"),
    "not_msgpack: truncated": ("not_msgpack", lambda: T3.encode()[:-10]),
    "not_msgpack: trailing bytes": ("not_msgpack", lambda: T3.encode() + b"\x00"),
    "not_msgpack: bad utf-8": ("not_msgpack", lambda: b"\x81\xa1t\xa2\xff\xfe"),
    "not_msgpack: ext type": ("not_msgpack", lambda: msgpack.packb(msgpack.ExtType(5, b"1234"))),
    "bad_envelope: list": ("bad_envelope", lambda: msgpack.packb([1, 2])),
    "bad_envelope: no t": ("bad_envelope", lambda: _with(T3, t=_DELETE)),
    "bad_envelope: ts": ("bad_envelope", lambda: _with(T3, ts=-5)),
    "bad_envelope: ts missing": ("bad_envelope", lambda: _with(T3, ts=_DELETE)),
    "unknown_type": ("unknown_type", lambda: _with(T3, t="teleport")),
    "bad_version": ("bad_version", lambda: _with(T3, v=2)),
    "bad_version: missing": ("bad_version", lambda: _with(T3, v=_DELETE)),
    "missing_field": ("missing_field", lambda: _with(T3, rewards=_DELETE)),
    "unknown_field": ("unknown_field", lambda: _with(T3, colour="red")),
    "bad_type: str for int": ("bad_type", lambda: _with(T3, episode="7")),
    "bad_type: bool for int": ("bad_type", lambda: _with(T3, episode=True)),
    "bad_type: nil optional": ("bad_type", lambda: _with(T3, priorities=None)),
    "bad_type: array not a map": ("bad_type", lambda: _with(T3, rewards=[0.0, 0.0, 0.0])),
    "out_of_range: action": ("out_of_range", lambda: _with(T3, actions=_array(np.array([0, 8, 1], np.uint8)))),
    "out_of_range: negative int8 action": (
        "out_of_range", lambda: _with(T3, actions=_array(np.array([0, -1, 1], np.int8)))),
    "out_of_range: n_actions": ("out_of_range", lambda: _with(T3, n_actions=0)),
    "out_of_range: rig": ("out_of_range", lambda: _with(T3, rig="drone")),
    "out_of_range: actor id": ("out_of_range", lambda: _with(T3, actor="a/b")),
    "out_of_range: done mid-segment": (
        "out_of_range", lambda: _with(T3, truncated=_array(np.array([True, False, False])))),
    "out_of_range: bool byte": ("out_of_range", lambda: _with(T3, truncated={
        "dtype": "bool", "shape": [3], "data": b"\x00\x02\x00"})),
    "out_of_range: epsilon": ("out_of_range", lambda: _with(samples()[2], epsilon=1.5)),
    "out_of_range: command": ("out_of_range", lambda: _with(samples()[-1], command="self_destruct")),
    "out_of_range: stats key": ("out_of_range", lambda: _with(samples()[4], values={"bad key!": 1})),
    "bad_dtype": ("bad_dtype", lambda: _with(T3, frames=_array(np.zeros((4, 84, 84), np.float32)))),
    "bad_shape: frame size": ("bad_shape", lambda: _with(T3, frames=_array(np.zeros((4, 83, 84), np.uint8)))),
    "bad_shape: frames vs steps": ("bad_shape", lambda: _with(T3, frames=_array(np.zeros((3, 84, 84), np.uint8)))),
    "bad_shape: rewards vs steps": ("bad_shape", lambda: _with(T3, rewards=_array(np.zeros(2, np.float32)))),
    "bad_shape: data length": ("bad_shape", lambda: _with(T3, rewards={
        "dtype": "float32", "shape": [3], "data": b"\x00" * 11})),
    "bad_shape: too many steps": ("bad_shape", lambda: _with(T3, actions={
        "dtype": "uint8", "shape": [MAX_T + 1], "data": b"\x00" * (MAX_T + 1)})),
    "bad_shape: claimed giant shape": ("bad_shape", lambda: _with(T3, frames={
        "dtype": "uint8", "shape": [10**9, 84, 84], "data": b""})),
    "non_finite: nan reward": ("non_finite", lambda: _with(T3, rewards=_array(np.array([0, np.nan, 0], np.float32)))),
    "non_finite: inf reward": ("non_finite", lambda: _with(T3, rewards=_array(np.array([0, 0, np.inf], np.float32)))),
    "non_finite: nan return": ("non_finite", lambda: _with(samples()[2], episode_return=float("nan"))),
    "bad_weights: not safetensors": ("bad_weights", lambda: _with(_weights(TS), tensors=b"\x05" * 100)),
    "bad_weights: wrong dtype": ("bad_weights", lambda: _with(_weights(TS, "float32"), dtype="float16")),
    "bad_weights: hole": ("bad_weights", lambda: _with(_weights(TS), tensors=_safetensors(
        b'{"a": {"dtype": "F16", "shape": [2], "data_offsets": [0, 4]}}', b"\x00" * 8))),
    "bad_weights: duplicate key": ("bad_weights", lambda: _with(_weights(TS), tensors=_safetensors(
        b'{"a": {"dtype": "F16", "shape": [2], "data_offsets": [0, 4]},'
        b' "a": {"dtype": "F16", "shape": [2], "data_offsets": [4, 8]}}', b"\x00" * 8))),
    "non_finite: nan weights": ("non_finite", lambda: _with(_weights(TS, "float32"), tensors=_safetensors(
        b'{"a": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}', np.float32("nan").tobytes()))),
}


@pytest.mark.parametrize("case", REJECTIONS, ids=str)
def test_rejection(case):
    reason, build = REJECTIONS[case]
    with pytest.raises(WireError) as info:
        decode(build())
    assert info.value.reason == reason, str(info.value)
    assert isinstance(info.value, ValueError)


def test_every_reason_is_exercised():
    covered = {reason for reason, _ in REJECTIONS.values()} | {"unexpected_type"}
    assert covered == set(wire.REASONS)
    with pytest.raises(WireError, match="unexpected_type"):
        Transitions.decode(Control(command="stop").encode())
    with pytest.raises(WireError, match="bad_type"):
        decode("not bytes")  # type: ignore[arg-type]


@pytest.mark.parametrize("payload", [
    b"\xdc\x00\x40" + b"\x80" * 64,  # array of 64 empty maps: more containers than any message has
    b"\x91" * 100_000 + b"\xc0",  # 100k nested arrays
    b"\xc6\xff\xff\xff\xff" + b"\x00" * 10,  # bin claiming 4 GiB
    b"\xdd\xff\xff\xff\xff",  # array claiming 4G entries
    b"\xdf\xff\xff\xff\xff",  # map claiming 4G entries
    b"\xdb\x00\x10\x00\x00" + b"a" * 100,  # str claiming 1 MiB
])
def test_adversarial_payloads_are_refused_without_allocating(payload):
    def refuse():
        with pytest.raises(WireError):
            decode(payload)

    assert allocation_peak(refuse) < 1_000_000 + 4 * len(payload)


def test_decode_counter_counts_instead_of_raising():
    counter = DecodeCounter()
    good = Control(command="stop").encode()
    assert isinstance(counter.decode(good), Control)
    assert counter.decode(b"\xc1") is None
    assert counter.decode(_with(T3, v=9)) is None
    assert counter.decode(good, expect=Transitions) is None
    counter.count("inbox_full")
    assert counter.snapshot() == {
        "wire/accepted": 1, "wire/rejected/bad_version": 1, "wire/rejected/inbox_full": 1,
        "wire/rejected/not_msgpack": 1, "wire/rejected/unexpected_type": 1,
    }
    assert "transitions" in counter.last_error or "inbox_full" in counter.last_error


# ---------------------------------------------------------------------------------------------------------
# JSON Schemas


def test_a_schema_per_type_and_it_is_valid():
    assert set(SCHEMAS) == set(wire.MESSAGE_TYPES)
    for schema in SCHEMAS.values():
        jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_encoded_messages_validate_against_their_schema(msg):
    VALIDATORS[msg.TYPE].validate(jsonable(raw(msg)))


def test_schemas_are_not_vacuous():
    validator = VALIDATORS["transitions"]
    d = jsonable(raw(make_transitions(t=2)))
    assert validator.is_valid(d)
    for broken in ({**d, "rig": "drone"}, {k: v for k, v in d.items() if k != "frames"},
                   {**d, "extra": 1}, {**d, "frames": {**d["frames"], "shape": [3, 84, 83]}}):
        assert not validator.is_valid(broken)


# ---------------------------------------------------------------------------------------------------------
# Fuzzing: decode returns a valid message or raises WireError; nothing else, and memory stays bounded.

def fuzz_seeds() -> list[bytes]:
    """Small valid messages of every type (small so that each example is fast)."""
    tiny = torch.nn.Linear(3, 2)
    seeds = [m for m in samples() if not isinstance(m, (Transitions, Weights))]
    seeds += [make_transitions(t=2), make_transitions(t=1, priorities=None, poses=None, run=None,
                                                      terminated=np.zeros(1, bool))]
    seeds += [Weights.from_state_dict(tiny.state_dict(), version=1, run="r", dtype=d) for d in ("float32", "float16")]
    return [m.encode() for m in seeds]


SEEDS = fuzz_seeds()

msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=12)
    | st.binary(max_size=64) | st.sampled_from(["uint8", "int8", "bool", "float32", "arm", "transitions"]),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=8,
)


def _check_outcome(payload: bytes) -> None:
    decoded = []

    def attempt():
        try:
            decoded.append(decode(payload))
        except WireError as e:
            event(f"refused {e.reason}")

    assert allocation_peak(attempt) < 1_000_000 + 2 * len(payload)
    if not decoded:
        return
    event(f"decoded {decoded[0].TYPE}")
    msg = decoded[0]
    # Whatever decodes is a valid message: it re-encodes to something that decodes the same, matches its
    # schema, and (for weights) loads.
    again = decode(msg.encode())
    assert_same(msg, again)
    VALIDATORS[msg.TYPE].validate(jsonable(msgpack.unpackb(payload, raw=False)))
    if isinstance(msg, Weights):
        assert msg.state_dict()


@pytest.fixture(scope="module")
def trace_memory():
    """One tracemalloc session for a whole fuzz test (starting it per example costs more than decoding)."""
    tracemalloc.start()
    yield
    tracemalloc.stop()


FUZZ = settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.binary(max_size=2048))
def test_fuzz_random_bytes(trace_memory, payload):
    _check_outcome(payload)


@FUZZ
@given(st.sampled_from(SEEDS), st.data())
def test_fuzz_byte_mutations(trace_memory, seed, data):
    payload = bytearray(seed)
    for _ in range(data.draw(st.integers(1, 4))):
        # Mostly flips: they keep the msgpack framing, so the decoder's field checks get exercised.
        op = data.draw(st.sampled_from(["flip"] * 6 + ["truncate", "insert", "delete"]))
        i = data.draw(st.integers(0, max(len(payload) - 1, 0)))
        if op == "flip" and payload:
            payload[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "truncate":
            del payload[i:]
        elif op == "insert":
            payload[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del payload[i:i + data.draw(st.integers(1, 8))]
    _check_outcome(bytes(payload))


def _paths(obj, prefix=()):
    """Every (path) into nested dicts/lists of a raw message."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


@FUZZ
@given(st.sampled_from(SEEDS), st.data())
def test_fuzz_structural_mutations(trace_memory, seed, data):
    d = msgpack.unpackb(seed, raw=False)
    path = data.draw(st.sampled_from([p for p in _paths(d) if p]))
    parent = d
    for key in path[:-1]:
        parent = parent[key]
    op = data.draw(st.sampled_from(["delete", "replace", "replace", "add"]))
    if op == "delete":
        del parent[path[-1]]
    elif op == "replace":
        parent[path[-1]] = data.draw(msgpack_values)
    elif isinstance(parent, dict):
        parent[data.draw(st.text(max_size=8))] = data.draw(msgpack_values)
    else:
        parent.append(data.draw(msgpack_values))
    _check_outcome(repack(d))
