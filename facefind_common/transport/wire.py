"""The wire format: the messages actors, learner, evaluator and recorder send each other over Zenoh.

Every message is one msgpack map: an envelope {"t": type, "v": version, "ts": sent time in ns since the
epoch} plus the fields of its type. Arrays travel as {"dtype": name, "shape": [...], "data": <bin>}, raw
little-endian bytes, so an 84x84 frame costs 7056 bytes and decoding is a zero-copy view.

| t             | class          | sent by            | what                                          |
|---------------|----------------|--------------------|-----------------------------------------------|
| "transitions" | `Transitions`  | actor              | a segment of one episode, T steps             |
| "episode"     | `EpisodeStats` | actor              | one finished episode                          |
| "weights"     | `Weights`      | learner            | the online network, safetensors bytes         |
| "stats"       | `Stats`        | any                | free-form scalar telemetry                    |
| "eval"        | `EvalResult`   | evaluator          | a greedy evaluation round                     |
| "control"     | `Control`      | operator / runner  | stop, pause, resume, checkpoint               |

`decode(payload)` is the only way bytes from the network become a message, and it trusts nothing: size,
msgpack structure, type, version, every field's type, range, dtype and shape are checked before anything is
allocated in proportion to what the sender claims; violations raise `WireError` (a ValueError) with a
`reason` slug. Services use `DecodeCounter`, which drops and counts instead of raising. `encode()` runs the
receiver's checks too, so whatever encodes also decodes. Nothing here unpickles: weights are safetensors.

`SCHEMAS` holds one JSON Schema per type, generated from the same field specs the decoder checks, for the
MCAP recorder. Bins appear there as base64 strings (`jsonable()` renders a raw message that way).
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack
import numpy as np

from facefind_common.core.mdp import N_ACTIONS, STATE_SIZE

RIGS = ("arm", "ptz")
NO_WEIGHTS = -1  # weights_version of a step acted before any weights arrived (random or initial policy)

# Limits on what a decoder accepts; each bounds an allocation a sender could otherwise choose.
MAX_MESSAGE_BYTES = 64 * 2**20  # weights of a few million fp32 parameters, with room
MAX_T = 1000  # steps in one Transitions segment (the paper's episodes have 20)
MAX_ARRAY_ELEMENTS = (MAX_T + 1) * STATE_SIZE * STATE_SIZE  # the largest array: frames of a MAX_T segment
MAX_POSE_DIM = 16
MAX_ACTIONS = 256  # actions travel as uint8
MAX_EPISODE_STEPS = 10**6
MAX_SCALARS = 128  # entries of a Stats dict
MAX_CONTROL_ARGS = 32
MAX_STR_LEN = 256  # a string value in Stats / Control args
MAX_PROBE_STATES = 256  # rows of EvalResult.q_values
MAX_TENSORS = 4096
MAX_SAFETENSORS_HEADER = 2**20
# msgpack-level bounds: no legitimate message has more containers or longer lists, so a payload made of
# millions of empty maps (1 byte each, ~64 bytes as Python dicts) is refused before it is built.
_MAX_CONTAINERS = 64
_MAX_LIST_LEN = 64
_MAX_MAP_LEN = 256
_MAX_MSGPACK_STR = 1024

_INT64_MAX = 2**63 - 1
_INT64_MIN = -(2**63)
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"  # actor/component/run ids; safe as a Zenoh key chunk
_ID_RE = re.compile(ID_PATTERN)
_SCALAR_KEY_PATTERN = r"^[A-Za-z0-9_.:/\-]{1,64}$"
_ARCH_PATTERN = r"^[\x21-\x7e]{1,128}$"  # printable ASCII, no spaces
CONTROL_COMMANDS = ("stop", "pause", "resume", "checkpoint")

# Wire dtype names -> explicit little-endian numpy dtypes (the bytes are the same on every host we run on).
_DTYPES = {
    "uint8": np.dtype("u1"),
    "int8": np.dtype("i1"),
    "bool": np.dtype("?"),
    "int64": np.dtype("<i8"),
    "float16": np.dtype("<f2"),
    "float32": np.dtype("<f4"),
}
_SAFETENSORS_DTYPES = {"float32": ("F32", 4), "float16": ("F16", 2)}

REASONS = (
    "too_large", "not_msgpack", "bad_envelope", "unknown_type", "bad_version", "unexpected_type",
    "missing_field", "unknown_field", "bad_type", "out_of_range", "bad_dtype", "bad_shape", "non_finite",
    "bad_weights",
)


class WireError(ValueError):
    """A payload or message that breaks the wire format. `reason` is one of REASONS (a counter key)."""

    def __init__(self, reason: str, message: str):
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {message}")
        self.reason = reason


# ---------------------------------------------------------------------------------------------------------
# Field specs: each checks one wire value (raising WireError), converts it to its Python value, converts
# a Python value back for the wire, and describes itself as JSON Schema.


@dataclass(frozen=True)
class _Int:
    lo: int = _INT64_MIN
    hi: int = _INT64_MAX
    optional: bool = False

    def check(self, name: str, v: Any) -> int:
        if type(v) is not int:  # bool is an int subclass; refuse it
            raise WireError("bad_type", f"{name} must be an integer, got {type(v).__name__}")
        if not self.lo <= v <= self.hi:
            raise WireError("out_of_range", f"{name}={v} outside [{self.lo}, {self.hi}]")
        return v

    def to_wire(self, name: str, v: Any) -> Any:
        return int(v) if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else v

    def schema(self) -> dict:
        return {"type": "integer", "minimum": self.lo, "maximum": self.hi}


@dataclass(frozen=True)
class _Float:
    lo: float = -math.inf
    hi: float = math.inf
    finite: bool = True
    optional: bool = False

    def check(self, name: str, v: Any) -> float:
        if type(v) not in (int, float):
            raise WireError("bad_type", f"{name} must be a number, got {type(v).__name__}")
        try:
            v = float(v)
        except OverflowError:
            raise WireError("out_of_range", f"{name} does not fit a float") from None
        if self.finite and not math.isfinite(v):
            raise WireError("non_finite", f"{name}={v}")
        if not math.isnan(v) and not self.lo <= v <= self.hi:
            raise WireError("out_of_range", f"{name}={v} outside [{self.lo}, {self.hi}]")
        return v

    def to_wire(self, name: str, v: Any) -> Any:
        return float(v) if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) else v

    def schema(self) -> dict:
        s: dict = {"type": "number"}
        if math.isfinite(self.lo):
            s["minimum"] = self.lo
        if math.isfinite(self.hi):
            s["maximum"] = self.hi
        return s


@dataclass(frozen=True)
class _Bool:
    optional: bool = False

    def check(self, name: str, v: Any) -> bool:
        if type(v) is not bool:
            raise WireError("bad_type", f"{name} must be a bool, got {type(v).__name__}")
        return v

    def to_wire(self, name: str, v: Any) -> Any:
        return bool(v) if isinstance(v, (bool, np.bool_)) else v

    def schema(self) -> dict:
        return {"type": "boolean"}


@dataclass(frozen=True)
class _Str:
    max_len: int = 64
    pattern: str | None = None
    choices: tuple[str, ...] | None = None
    optional: bool = False

    def check(self, name: str, v: Any) -> str:
        if type(v) is not str:
            raise WireError("bad_type", f"{name} must be a string, got {type(v).__name__}")
        if self.choices is not None and v not in self.choices:
            raise WireError("out_of_range", f"{name}={v[:40]!r} not one of {self.choices}")
        if len(v) > self.max_len:
            raise WireError("out_of_range", f"{name} longer than {self.max_len} characters")
        if self.pattern is not None and not re.fullmatch(self.pattern, v):
            raise WireError("out_of_range", f"{name}={v[:40]!r} does not match {self.pattern}")
        return v

    def to_wire(self, name: str, v: Any) -> Any:
        return v

    def schema(self) -> dict:
        if self.choices is not None:
            return {"type": "string", "enum": list(self.choices)}
        s: dict = {"type": "string", "maxLength": self.max_len}
        if self.pattern is not None:
            s["pattern"] = self.pattern
        return s


@dataclass(frozen=True)
class _FloatList:
    """A short list of finite floats (a pose), kept as a plain msgpack array: readable in a recording."""

    max_len: int = MAX_POSE_DIM
    optional: bool = False

    def check(self, name: str, v: Any) -> tuple[float, ...]:
        if type(v) is not list:
            raise WireError("bad_type", f"{name} must be a list, got {type(v).__name__}")
        if len(v) > self.max_len:
            raise WireError("out_of_range", f"{name} has more than {self.max_len} entries")
        return tuple(_Float().check(f"{name}[{i}]", x) for i, x in enumerate(v))

    def to_wire(self, name: str, v: Any) -> Any:
        if isinstance(v, (list, tuple, np.ndarray)):
            return [_Float().to_wire(name, x) for x in v]
        return v

    def schema(self) -> dict:
        return {"type": "array", "items": {"type": "number"}, "maxItems": self.max_len}


@dataclass(frozen=True)
class _Scalars:
    """A bounded dict of named scalars: str -> bool | int | float | str. Floats may be NaN/inf here: a NaN
    loss is information, not corruption."""

    max_items: int = MAX_SCALARS
    optional: bool = False

    def check(self, name: str, v: Any) -> dict[str, bool | int | float | str]:
        if type(v) is not dict:
            raise WireError("bad_type", f"{name} must be a map, got {type(v).__name__}")
        if len(v) > self.max_items:
            raise WireError("out_of_range", f"{name} has more than {self.max_items} entries")
        for key, x in v.items():
            if type(key) is not str or not re.fullmatch(_SCALAR_KEY_PATTERN, key):
                raise WireError("out_of_range", f"{name} key {str(key)[:40]!r} does not match {_SCALAR_KEY_PATTERN}")
            if type(x) is int and not _INT64_MIN <= x <= _INT64_MAX:
                raise WireError("out_of_range", f"{name}[{key}] outside int64")
            if type(x) is str and len(x) > MAX_STR_LEN:
                raise WireError("out_of_range", f"{name}[{key}] longer than {MAX_STR_LEN} characters")
            if type(x) not in (bool, int, float, str):
                raise WireError("bad_type", f"{name}[{key}] must be bool, int, float or str")
        return dict(v)

    def to_wire(self, name: str, v: Any) -> Any:
        if not isinstance(v, Mapping):
            return v
        out = {}
        for key, x in v.items():
            if isinstance(x, np.generic):
                x = x.item()
            out[key] = x
        return out

    def schema(self) -> dict:
        return {
            "type": "object",
            "maxProperties": self.max_items,
            "propertyNames": {"pattern": _SCALAR_KEY_PATTERN},
            "additionalProperties": {"type": ["boolean", "integer", "number", "string"], "maxLength": MAX_STR_LEN},
        }


_BIN_SCHEMA_NOTE = "msgpack bin; base64 when rendered as JSON"


@dataclass(frozen=True)
class _Bytes:
    max_len: int = MAX_MESSAGE_BYTES
    optional: bool = False

    def check(self, name: str, v: Any) -> bytes:
        if type(v) is not bytes:
            raise WireError("bad_type", f"{name} must be bin, got {type(v).__name__}")
        if len(v) > self.max_len:
            raise WireError("too_large", f"{name} is {len(v)} bytes, limit {self.max_len}")
        return v

    def to_wire(self, name: str, v: Any) -> Any:
        return bytes(v) if isinstance(v, (bytearray, memoryview)) else v

    def schema(self) -> dict:
        return {"type": "string", "contentEncoding": "base64", "description": _BIN_SCHEMA_NOTE}


Dim = int | tuple[int, int]  # an exact size, or an inclusive (lo, hi) range


@dataclass(frozen=True)
class _Array:
    """An n-d array as {"dtype", "shape", "data"}. Decodes to a read-only numpy view of the payload."""

    dtypes: tuple[str, ...]  # accepted on the wire; the first is what encode() casts other dtypes to
    dims: tuple[Dim, ...]
    finite: bool = False
    optional: bool = False

    def check(self, name: str, v: Any) -> np.ndarray:
        if type(v) is not dict or set(v) != {"dtype", "shape", "data"}:
            raise WireError("bad_type", f"{name} must be a map with exactly dtype, shape, data")
        dtype, shape, data = v["dtype"], v["shape"], v["data"]
        if type(dtype) is not str or dtype not in self.dtypes:
            raise WireError("bad_dtype", f"{name} dtype {str(dtype)[:20]!r} not one of {self.dtypes}")
        if type(shape) is not list or len(shape) != len(self.dims) or any(type(d) is not int for d in shape):
            raise WireError("bad_shape", f"{name} shape must be a list of {len(self.dims)} integers")
        for axis, (d, want) in enumerate(zip(shape, self.dims, strict=True)):
            lo, hi = (want, want) if isinstance(want, int) else want
            if not lo <= d <= hi:
                raise WireError("bad_shape", f"{name} shape {shape}: axis {axis} outside [{lo}, {hi}]")
        n = math.prod(shape)
        if n > MAX_ARRAY_ELEMENTS:
            raise WireError("too_large", f"{name} has {n} elements, limit {MAX_ARRAY_ELEMENTS}")
        if type(data) not in (bytes, memoryview):
            raise WireError("bad_type", f"{name} data must be bin")
        np_dtype = _DTYPES[dtype]
        if len(data) != n * np_dtype.itemsize:
            raise WireError("bad_shape", f"{name}: {len(data)} bytes for shape {shape} of {dtype}")
        if dtype == "bool":
            raw = np.frombuffer(data, np.uint8)
            if raw.size and raw.max() > 1:  # any other byte is not a numpy bool and compares unpredictably
                raise WireError("out_of_range", f"{name}: bool bytes must be 0 or 1")
        arr = np.frombuffer(data, np_dtype).reshape(shape)
        if self.finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise WireError("non_finite", f"{name} holds NaN or inf")
        return arr

    def to_wire(self, name: str, v: Any) -> Any:
        try:
            arr = np.asarray(v)
        except Exception as e:  # ragged lists and the like
            raise WireError("bad_type", f"{name}: not an array ({e})") from None
        wire_name = arr.dtype.name if arr.dtype.name in self.dtypes else self.dtypes[0]
        target = _DTYPES[wire_name]
        if arr.dtype != target:
            if arr.dtype.kind not in "biuf":
                raise WireError("bad_dtype", f"{name}: cannot send dtype {arr.dtype}")
            cast = arr.astype(target)
            # Integer and bool fields must survive the cast exactly (action 300 must not become 44).
            if target.kind in "biu" and not np.array_equal(cast, arr):
                raise WireError("out_of_range", f"{name}: values do not fit {wire_name}")
            arr = cast
        arr = np.ascontiguousarray(arr)
        return {"dtype": wire_name, "shape": list(arr.shape), "data": memoryview(arr).cast("B")}

    def schema(self) -> dict:
        dims = []
        for d in self.dims:
            lo, hi = (d, d) if isinstance(d, int) else d
            dims.append({"type": "integer", "minimum": lo, "maximum": hi})
        return {
            "type": "object",
            "required": ["dtype", "shape", "data"],
            "additionalProperties": False,
            "properties": {
                "dtype": {"enum": list(self.dtypes)},
                "shape": {"type": "array", "prefixItems": dims, "items": False, "minItems": len(dims)},
                "data": {"type": "string", "contentEncoding": "base64",
                         "description": f"{_BIN_SCHEMA_NOTE}: the array's little-endian bytes, C order"},
            },
        }


_ID = _Str(64, ID_PATTERN)
_RIG = _Str(choices=RIGS)
_VERSION = _Int(NO_WEIGHTS, _INT64_MAX)


# ---------------------------------------------------------------------------------------------------------
# Messages


@dataclass(kw_only=True, eq=False)
class Message:
    """Base of all messages. `ts` is the sent time in ns since the epoch; 0 means "stamp it at encode()"."""

    TYPE: ClassVar[str]
    VERSION: ClassVar[int] = 1
    FIELDS: ClassVar[dict[str, Any]]

    ts: int = 0

    def encode(self) -> bytes:
        wire: dict[str, Any] = {"t": self.TYPE, "v": self.VERSION, "ts": self.ts or time.time_ns()}
        for name, spec in self.FIELDS.items():
            value = getattr(self, name)
            if value is None and spec.optional:
                continue  # optional fields travel as absent, never as nil
            wire[name] = spec.to_wire(name, value)
        type(self)._from_wire(wire)  # the receiver's checks: what encodes, decodes
        try:
            payload = msgpack.packb(wire, use_bin_type=True)
        except (TypeError, ValueError, OverflowError) as e:
            raise WireError("bad_type", f"cannot pack: {e}") from None
        if len(payload) > MAX_MESSAGE_BYTES:
            raise WireError("too_large", f"{len(payload)} bytes, limit {MAX_MESSAGE_BYTES}")
        return payload

    @classmethod
    def decode(cls, payload: bytes) -> Message:
        """decode() that also insists on this type."""
        return decode(payload, expect=cls)

    @classmethod
    def _from_wire(cls, wire: dict) -> Message:
        missing = [n for n, spec in cls.FIELDS.items() if not spec.optional and n not in wire]
        if missing:
            raise WireError("missing_field", f"{cls.TYPE} lacks {missing}")
        unknown = [str(k)[:40] for k in wire if k not in cls.FIELDS and k not in ("t", "v", "ts")]
        if unknown:
            raise WireError("unknown_field", f"{cls.TYPE} has unknown fields {unknown[:5]}")
        values = {n: spec.check(n, wire[n]) for n, spec in cls.FIELDS.items() if n in wire}
        msg = cls(ts=_check_ts(wire.get("ts")), **values)
        msg._check()
        return msg

    def _check(self) -> None:
        """Cross-field checks (lengths that must agree, value ranges that depend on other fields)."""

    @classmethod
    def json_schema(cls) -> dict:
        properties = {
            "t": {"const": cls.TYPE},
            "v": {"const": cls.VERSION},
            "ts": {"type": "integer", "minimum": 1, "maximum": _INT64_MAX, "description": "sent, ns since epoch"},
        }
        properties.update({n: spec.schema() for n, spec in cls.FIELDS.items()})
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "$id": f"facefind/{cls.TYPE}/v{cls.VERSION}",
            "title": f"facefind.{cls.__name__}",
            "description": (cls.__doc__ or "").strip().splitlines()[0] + " Encoded as msgpack.",
            "type": "object",
            "required": ["t", "v", "ts"] + [n for n, spec in cls.FIELDS.items() if not spec.optional],
            "properties": properties,
            "additionalProperties": False,
        }


def _check_ts(ts: Any) -> int:
    if type(ts) is not int or not 0 < ts <= _INT64_MAX:
        raise WireError("bad_envelope", f"ts must be a positive int64 (ns since epoch), got {str(ts)[:30]}")
    return ts


@dataclass(kw_only=True, eq=False)
class Transitions(Message):
    """A segment of T consecutive steps of one episode: step t goes frames[t] -> frames[t+1].

    Only the segment's last step may be terminated or truncated. weights_version[t] is the weights version
    the actor acted with at step t (NO_WEIGHTS before any arrived). Decoded arrays are read-only views.
    """

    TYPE: ClassVar[str] = "transitions"
    FIELDS: ClassVar[dict[str, Any]] = {
        "rig": _RIG,
        "actor": _ID,
        "run": _Str(64, ID_PATTERN, optional=True),  # learner run id of the weights acted with
        "episode": _Int(0),
        "first_step": _Int(0, MAX_EPISODE_STEPS),  # index within the episode of step 0 of this segment
        "frames": _Array(("uint8",), ((2, MAX_T + 1), STATE_SIZE, STATE_SIZE)),
        "actions": _Array(("uint8", "int8"), ((1, MAX_T),)),
        "rewards": _Array(("float32",), ((1, MAX_T),), finite=True),
        "terminated": _Array(("bool",), ((1, MAX_T),)),
        "truncated": _Array(("bool",), ((1, MAX_T),)),
        "weights_version": _Array(("int64",), ((1, MAX_T),)),
        "priorities": _Array(("float32",), ((1, MAX_T),), finite=True, optional=True),
        "poses": _Array(("float32",), ((2, MAX_T + 1), (1, MAX_POSE_DIM)), finite=True, optional=True),
        # Face box per frame, x, y, w, h normalised to [0, 1] of the full frame; NaN where none was detected.
        "faces": _Array(("float32",), ((2, MAX_T + 1), 4), optional=True),
        "real": _Bool(),
        "n_actions": _Int(1, MAX_ACTIONS),
    }

    rig: str
    actor: str
    episode: int
    frames: np.ndarray  # (T+1, 84, 84) uint8
    actions: np.ndarray  # (T,) uint8
    rewards: np.ndarray  # (T,) float32
    terminated: np.ndarray  # (T,) bool
    truncated: np.ndarray  # (T,) bool
    weights_version: np.ndarray  # (T,) int64
    real: bool = False
    n_actions: int = N_ACTIONS
    first_step: int = 0
    run: str | None = None
    priorities: np.ndarray | None = None  # (T,) float32, >= 0
    poses: np.ndarray | None = None  # (T+1, k) float32
    faces: np.ndarray | None = None  # (T+1, 4) float32, normalised x, y, w, h; NaN = no face

    @property
    def n_steps(self) -> int:
        return len(self.actions)

    def _check(self) -> None:
        t = self.n_steps
        if self.frames.shape[0] != t + 1:
            raise WireError("bad_shape", f"frames has {self.frames.shape[0]} frames for {t} steps (want T+1)")
        for name in ("rewards", "terminated", "truncated", "weights_version", "priorities"):
            arr = getattr(self, name)
            if arr is not None and arr.shape != (t,):
                raise WireError("bad_shape", f"{name} has shape {arr.shape}, want ({t},)")
        for name in ("poses", "faces"):
            arr = getattr(self, name)
            if arr is not None and arr.shape[0] != t + 1:
                raise WireError("bad_shape", f"{name} has {arr.shape[0]} rows for {t} steps (want T+1)")
        if self.faces is not None:
            known = self.faces[~np.isnan(self.faces)]
            if known.size and (known.min() < 0 or known.max() > 1):
                raise WireError("out_of_range", "faces must be normalised to [0, 1] (or NaN)")
        if self.actions.dtype == np.int8:
            if (self.actions < 0).any():
                raise WireError("out_of_range", "negative action")
            self.actions = self.actions.view(np.uint8)
        if int(self.actions.max()) >= self.n_actions:
            raise WireError("out_of_range", f"action {int(self.actions.max())} >= n_actions={self.n_actions}")
        done = self.terminated[:-1] | self.truncated[:-1]
        if done.any():
            raise WireError("out_of_range", f"step {int(np.argmax(done))} ends the episode before the segment does")
        if int(self.weights_version.min()) < NO_WEIGHTS:
            raise WireError("out_of_range", f"weights_version below {NO_WEIGHTS}")
        if self.priorities is not None and (self.priorities < 0).any():
            raise WireError("out_of_range", "negative priority")

    @property
    def obs(self) -> np.ndarray:
        return self.frames[:-1]

    @property
    def next_obs(self) -> np.ndarray:
        return self.frames[1:]


@dataclass(kw_only=True, eq=False)
class EpisodeStats(Message):
    """One finished episode, as the actor saw it."""

    TYPE: ClassVar[str] = "episode"
    FIELDS: ClassVar[dict[str, Any]] = {
        "rig": _RIG,
        "actor": _ID,
        "episode": _Int(0),
        "steps": _Int(0, MAX_EPISODE_STEPS),
        "episode_return": _Float(-1e9, 1e9),
        "success": _Bool(),
        "epsilon": _Float(0.0, 1.0),
        "weights_version": _VERSION,
        "start_pose": _FloatList(),
        "env_steps_per_s": _Float(0.0, 1e9),
        "real": _Bool(),
    }

    rig: str
    actor: str
    episode: int
    steps: int
    episode_return: float
    success: bool
    epsilon: float
    weights_version: int
    start_pose: tuple[float, ...] = ()
    env_steps_per_s: float = 0.0
    real: bool = False


@dataclass(kw_only=True, eq=False)
class Weights(Message):
    """The learner's online network: safetensors bytes of one float dtype, a version monotonic per run."""

    TYPE: ClassVar[str] = "weights"
    VERSION: ClassVar[int] = 2  # v2: `arch` in the checkpoints' fingerprint format (v1 had a second format)
    FIELDS: ClassVar[dict[str, Any]] = {
        "version": _Int(0),
        "run": _ID,
        "arch": _Str(128, _ARCH_PATTERN),
        "dtype": _Str(choices=tuple(_SAFETENSORS_DTYPES)),
        "tensors": _Bytes(),
        "epsilon": _Float(0.0, 1.0, optional=True),
    }

    version: int
    run: str
    arch: str  # arch_fingerprint() of the network: an actor refuses weights for another architecture
    dtype: str  # "float32" | "float16"; every tensor has it
    tensors: bytes  # safetensors
    # The learner's exploration schedule at this version (DQNConfig's linear epsilon at the env steps it has
    # taken in): what an actor on the linear schedule acts with, so that the distributed system explores as
    # `facefind train` does, --set eps_* overrides included. None: the actor falls back to the defaults.
    epsilon: float | None = None

    def _check(self) -> None:
        _check_safetensors(self.tensors, self.dtype)

    @classmethod
    def from_state_dict(cls, state_dict: Mapping[str, Any], *, version: int, run: str,
                        dtype: str = "float32", arch: str | None = None, epsilon: float | None = None) -> Weights:
        """Pack a torch state_dict (floating tensors only), cast to `dtype`, as safetensors."""
        import torch
        from safetensors.torch import save

        if dtype not in _SAFETENSORS_DTYPES:
            raise WireError("out_of_range", f"dtype {dtype!r} not one of {tuple(_SAFETENSORS_DTYPES)}")
        target = getattr(torch, dtype)
        tensors = {}
        for name, t in state_dict.items():
            if not t.is_floating_point():
                raise WireError("bad_weights", f"tensor {name} is {t.dtype}, only floating tensors travel")
            tensors[name] = t.detach().to(device="cpu", dtype=target).contiguous()
        return cls(version=version, run=run, arch=arch or arch_fingerprint(state_dict), dtype=dtype,
                   tensors=save(tensors), epsilon=epsilon)

    def state_dict(self) -> dict[str, Any]:
        """The tensors as torch CPU tensors of `dtype` (load_state_dict casts them into the module)."""
        from safetensors.torch import load

        return load(self.tensors)


def arch_fingerprint(state_dict: Mapping[str, Any]) -> str:
    """A short hash of tensor names and shapes (not values): equal for two networks whose weights are
    interchangeable. The one architecture fingerprint: Weights.arch, and (rl.network.fingerprint) the one
    checkpoints and weights files store, so it must not change format."""
    spec = ";".join(f"{name}:{tuple(int(d) for d in t.shape)}" for name, t in state_dict.items())
    return hashlib.sha256(spec.encode()).hexdigest()[:16]


def _check_safetensors(data: bytes, dtype: str) -> None:
    """Checks the safetensors layout without torch: a JSON header of tensors of `dtype` whose byte ranges
    tile the data area exactly, and finite values (NaN weights would make every actor's argmax garbage)."""
    if len(data) < 8:
        raise WireError("bad_weights", "shorter than the 8-byte safetensors header length")
    n = int.from_bytes(data[:8], "little")
    if n > MAX_SAFETENSORS_HEADER or 8 + n > len(data):
        raise WireError("bad_weights", f"header length {n} does not fit {len(data)} bytes")
    try:
        header = json.loads(data[8:8 + n].decode("utf-8"), object_pairs_hook=_no_duplicate_keys)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise WireError("bad_weights", f"header is not JSON ({type(e).__name__})") from None
    if type(header) is not dict:
        raise WireError("bad_weights", "header is not a JSON object")
    meta = header.pop("__metadata__", {})
    if type(meta) is not dict or any(type(v) is not str for v in meta.values()):
        raise WireError("bad_weights", "__metadata__ must map str to str")
    if not 1 <= len(header) <= MAX_TENSORS:
        raise WireError("bad_weights", f"{len(header)} tensors, want 1..{MAX_TENSORS}")
    code, itemsize = _SAFETENSORS_DTYPES[dtype]
    spans = []
    for name, info in header.items():
        if (type(info) is not dict or set(info) != {"dtype", "shape", "data_offsets"}
                or info["dtype"] != code
                or type(info["shape"]) is not list or len(info["shape"]) > 8
                or any(type(d) is not int or d < 0 for d in info["shape"])
                or type(info["data_offsets"]) is not list or len(info["data_offsets"]) != 2
                or any(type(o) is not int for o in info["data_offsets"])):
            raise WireError("bad_weights", f"tensor {name[:40]!r}: want {{dtype: {code}, shape, data_offsets}}")
        begin, end = info["data_offsets"]
        if end - begin != math.prod(info["shape"]) * itemsize:
            raise WireError("bad_weights", f"tensor {name[:40]!r}: offsets do not match its shape")
        spans.append((begin, end))
    spans.sort()
    body = len(data) - 8 - n
    position = 0
    for begin, end in spans:
        if begin != position:
            raise WireError("bad_weights", "tensor byte ranges overlap or leave holes")
        position = end
    if position != body:
        raise WireError("bad_weights", f"tensors cover {position} of {body} data bytes")
    values = np.frombuffer(data, _DTYPES[dtype], offset=8 + n) if body else np.empty(0)
    if not np.isfinite(values).all():
        raise WireError("non_finite", "weights hold NaN or inf")


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate key")  # the Rust safetensors loader would refuse it
    return out


@dataclass(kw_only=True, eq=False)
class Stats(Message):
    """Free-form scalar telemetry of one component (loss, rates, queue depths, decode counters...)."""

    TYPE: ClassVar[str] = "stats"
    FIELDS: ClassVar[dict[str, Any]] = {"component": _ID, "values": _Scalars()}

    component: str
    values: dict[str, bool | int | float | str]


@dataclass(kw_only=True, eq=False)
class EvalResult(Message):
    """A greedy evaluation round; q_values[i, a] is Q(probe state i, action a), may be non-finite (that is
    what divergence looks like)."""

    TYPE: ClassVar[str] = "eval"
    FIELDS: ClassVar[dict[str, Any]] = {
        "iteration": _Int(0),
        "avg_steps": _Float(0.0, float(MAX_EPISODE_STEPS)),
        "avg_reward": _Float(-1e9, 1e9),
        "success_rate": _Float(0.0, 1.0),
        "optimality_gap": _Float(-1e9, 1e9),
        "n_episodes": _Int(0, MAX_EPISODE_STEPS),
        "q_values": _Array(("float32",), ((1, MAX_PROBE_STATES), (1, MAX_ACTIONS)), optional=True),
        "evaluator": _Str(64, ID_PATTERN, optional=True),  # component id: one stream per evaluator
        "persons": _Str(64, r"^[0-9][0-9,\-]*$", optional=True),  # evaluated on, as --persons writes them
        "held_out": _Bool(optional=True),  # True: none of `persons` was trained on
        "variants": _Str(16, r"^[0-9][0-9,\-]*$", optional=True),  # capture variants evaluated on (ptz: 0, 1)
    }

    iteration: int
    avg_steps: float
    avg_reward: float
    success_rate: float
    optimality_gap: float
    n_episodes: int
    q_values: np.ndarray | None = None
    evaluator: str | None = None
    persons: str | None = None
    held_out: bool | None = None
    variants: str | None = None


@dataclass(kw_only=True, eq=False)
class Control(Message):
    """An operator command for every component of a rig, or one (by key)."""

    TYPE: ClassVar[str] = "control"
    FIELDS: ClassVar[dict[str, Any]] = {
        "command": _Str(choices=CONTROL_COMMANDS),
        "args": _Scalars(MAX_CONTROL_ARGS),
    }

    command: str
    args: dict[str, bool | int | float | str] | None = None

    def __post_init__(self) -> None:
        if self.args is None:
            self.args = {}


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Transitions, EpisodeStats, Weights, Stats, EvalResult, Control)
}
SCHEMAS: dict[str, dict] = {t: cls.json_schema() for t, cls in MESSAGE_TYPES.items()}


# ---------------------------------------------------------------------------------------------------------
# Decoding


def _unpack(payload: bytes) -> Any:
    containers = 0

    def count(container: Any) -> Any:  # called once per map and per array msgpack builds
        nonlocal containers
        containers += 1
        if containers > _MAX_CONTAINERS:
            raise WireError("too_large", f"more than {_MAX_CONTAINERS} maps/arrays")
        return container

    try:
        return msgpack.unpackb(
            payload, raw=False, strict_map_key=True, object_hook=count, list_hook=count,
            max_str_len=_MAX_MSGPACK_STR, max_bin_len=MAX_MESSAGE_BYTES, max_array_len=_MAX_LIST_LEN,
            max_map_len=_MAX_MAP_LEN, max_ext_len=0,
        )
    except WireError:
        raise
    except ValueError as e:
        if "exceeds max_" in str(e) and "max_ext_len" not in str(e):  # longer than any message holds
            raise WireError("too_large", str(e)[:80]) from None
        raise WireError("not_msgpack", f"{type(e).__name__}: {str(e)[:80]}") from None
    except Exception as e:  # msgpack raises ValueError, FormatError, StackError, UnicodeDecodeError, ...
        raise WireError("not_msgpack", f"{type(e).__name__}: {str(e)[:80]}") from None


def decode(payload: bytes | bytearray | memoryview, *, expect: type[Message] | None = None,
           max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Bytes from the network -> a checked message, or WireError. `expect` refuses other types early."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("bad_type", f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise WireError("too_large", f"{len(payload)} bytes, limit {max_bytes}")
    wire = _unpack(bytes(payload) if not isinstance(payload, bytes) else payload)
    if type(wire) is not dict:
        raise WireError("bad_envelope", f"top level is {type(wire).__name__}, want a map")
    t, v = wire.get("t"), wire.get("v")
    if type(t) is not str:
        raise WireError("bad_envelope", "no message type 't'")
    cls = MESSAGE_TYPES.get(t)
    if cls is None:
        raise WireError("unknown_type", f"{t[:40]!r}")
    if type(v) is not int or v != cls.VERSION:
        raise WireError("bad_version", f"{t} v={str(v)[:20]}, this build reads v={cls.VERSION}")
    if expect is not None and not issubclass(cls, expect):
        raise WireError("unexpected_type", f"got {t}, want {expect.TYPE}")
    return cls._from_wire(wire)


class DecodeCounter:
    """Decode-or-count for services: a bad payload becomes None and +1 on its reason, never an exception.

    Thread-safe (Zenoh callbacks run on other threads). `snapshot()` is ready to go into a Stats message.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.last_error: str | None = None

    def decode(self, payload: bytes, expect: type[Message] | None = None) -> Message | None:
        try:
            msg = decode(payload, expect=expect)
        except WireError as e:
            self.count(e.reason, str(e))
            return None
        with self._lock:
            self.accepted += 1
        return msg

    def count(self, reason: str, detail: str | None = None) -> None:
        """Counts a drop that happened outside decode() (e.g. a full inbox)."""
        with self._lock:
            self.rejected[reason] += 1
            self.last_error = detail or reason

    def snapshot(self, prefix: str = "wire") -> dict[str, int]:
        with self._lock:
            out = {f"{prefix}/accepted": self.accepted}
            out.update({f"{prefix}/rejected/{r}": n for r, n in sorted(self.rejected.items())})
        return out


def jsonable(obj: Any) -> Any:
    """A raw unpacked message with bins as base64 strings: what SCHEMAS describe, and JSON-dumpable."""
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(obj)).decode("ascii")
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [jsonable(v) for v in obj]
    return obj
