"""The bus key space, defined once: every key a service publishes or subscribes on, the expressions that
select them, and the any-rig patterns the router's access control (transport/auth.py) is generated from.

<rig> is "arm" or "ptz"; ids match wire.ID_PATTERN, so they are single key chunks.

| key                                 | kind       | payload        | congestion | from -> to                  |
|-------------------------------------|------------|----------------|------------|-----------------------------|
| facefind/<rig>/transitions/<actor>  | pub/sub    | Transitions    | BLOCK      | actor -> learner, recorder  |
| facefind/<rig>/episodes/<actor>     | pub/sub    | EpisodeStats   | BLOCK      | actor -> learner, recorder  |
| facefind/<rig>/weights              | pub/sub    | Weights        | DROP       | learner -> actors           |
| facefind/<rig>/weights/latest       | queryable  | Weights (*)    | -          | learner answers joiners     |
| facefind/<rig>/stats/<component>    | pub/sub    | Stats          | DROP       | any -> recorder             |
| facefind/<rig>/eval                 | pub/sub    | EvalResult     | BLOCK      | evaluator -> recorder       |
| facefind/<rig>/alive/<component>    | liveliness | (token)        | -          | every service               |
| facefind/<rig>/control              | pub/sub    | Control        | BLOCK      | operator -> all of a rig    |
| facefind/<rig>/control/<component>  | pub/sub    | Control        | BLOCK      | operator -> one component   |
| facefind/<rig>/bridge/find          | queryable  | (find reply)   | -          | operator -> the ptz bridge  |

(*) or a small "not modified" / "rate limited" reply (bus.AnswerLimits): a querier that names the version it
has gets no second copy, and full answers are rationed per querier.

Topics of the recording (no bus key; the recorder and the live view write them): <weights key>/header (the
recorder's facefind.WeightsHeader records) and facefind/<rig>/membership (join/leave events).

The congestion control of each kind is bus.QOS; why each is what it is, the module doc of bus.py.
"""

from __future__ import annotations

import re

from facefind_common.transport.wire import ID_PATTERN, RIGS

ROOT = "facefind"

# The kind: the chunk after facefind/<rig>/ (bus.QOS is keyed by it; key_kind() reads it back).
TRANSITIONS, EPISODES, WEIGHTS, STATS, EVAL, ALIVE, CONTROL = (
    "transitions", "episodes", "weights", "stats", "eval", "alive", "control")
LATEST = "latest"  # weights/latest: the learner's queryable
BRIDGE = "bridge"  # bridge/find: the ptz bridge's queryable
FIND = "find"
HEADER = "header"  # <weights key>/header: a recording topic
MEMBERSHIP = "membership"  # facefind/<rig>/membership: a recording topic


def _chunk(what: str, value: str, wildcard: bool) -> str:
    if wildcard and value == "*":
        return value
    if not isinstance(value, str) or not re.fullmatch(ID_PATTERN, value):
        raise ValueError(f"{what} {value!r} must match {ID_PATTERN}" + (" or be '*'" if wildcard else ""))
    return value


def _rig(rig: str, wildcard: bool = True) -> str:
    if rig in RIGS or (wildcard and rig == "*"):
        return rig
    raise ValueError(f"rig {rig!r} not one of {RIGS}")


# ---------------------------------------------------------------------------------------------------------
# Keys of one rig (a component or actor "*" selects all of them)


def transitions_key(rig: str, actor: str = "*") -> str:
    return f"{ROOT}/{_rig(rig)}/{TRANSITIONS}/{_chunk('actor', actor, True)}"


def episodes_key(rig: str, actor: str = "*") -> str:
    return f"{ROOT}/{_rig(rig)}/{EPISODES}/{_chunk('actor', actor, True)}"


def weights_key(rig: str) -> str:
    return f"{ROOT}/{_rig(rig, wildcard=False)}/{WEIGHTS}"


def weights_latest_key(rig: str) -> str:
    return f"{weights_key(rig)}/{LATEST}"


def stats_key(rig: str, component: str = "*") -> str:
    return f"{ROOT}/{_rig(rig)}/{STATS}/{_chunk('component', component, True)}"


def eval_key(rig: str) -> str:
    return f"{ROOT}/{_rig(rig)}/{EVAL}"


def alive_key(rig: str, component: str = "*") -> str:
    return f"{ROOT}/{_rig(rig)}/{ALIVE}/{_chunk('component', component, True)}"


def control_key(rig: str, component: str | None = None) -> str:
    """The rig-wide control key, or one component's. A service subscribes to both."""
    base = f"{ROOT}/{_rig(rig)}/{CONTROL}"
    return base if component is None else f"{base}/{_chunk('component', component, False)}"


def find_key(rig: str = "ptz") -> str:
    """The ptz bridge's queryable: one greedy search of the camera, answered with the episode (`facefind find`)."""
    return f"{ROOT}/{_rig(rig, wildcard=False)}/{BRIDGE}/{FIND}"


def everything(rig: str | None = None) -> str:
    """Every key of one rig, or of all rigs (None): what the recorder subscribes to."""
    return f"{ROOT}/{_rig(rig)}/**" if rig else f"{ROOT}/**"


def weights_header_topic(weights_key_: str) -> str:
    """The recording topic of a weights key's facefind.WeightsHeader records."""
    return f"{weights_key_}/{HEADER}"


def membership_topic(rig: str) -> str:
    """The recording's (and live view's) join/leave events of a rig: no bus key, a topic of the mirrors."""
    return f"{ROOT}/{rig}/{MEMBERSHIP}"


# ---------------------------------------------------------------------------------------------------------
# Patterns of any rig, for the access control ("$*" in `component` matches within a chunk: "actor$*")


def any_rig(kind: str, component: str | None = None) -> str:
    """facefind/*/<kind>[/<component>]: `kind` one of the kinds above, or a path of them like weights/latest."""
    return f"{ROOT}/*/{kind}" + ("" if component is None else f"/{component}")


# ---------------------------------------------------------------------------------------------------------
# Reading keys back


def split_key(key: str) -> tuple[str, str, str] | None:
    """'facefind/arm/transitions/a0' -> ('arm', 'transitions', 'a0'); ('arm', 'eval', '') for a key with no
    name; None for anything that is not facefind/<rig>/<kind>[/...] (another system's key, a bad rig)."""
    parts = str(key).split("/", 3)
    if len(parts) < 3 or parts[0] != ROOT or parts[1] not in RIGS or not parts[2]:
        return None
    return parts[1], parts[2], parts[3] if len(parts) > 3 else ""


def key_kind(key: str) -> str:
    """'facefind/arm/transitions/a0' -> 'transitions'."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"{key!r} is not a {ROOT}/<rig>/<kind>/... key")
    return parts[2]


def is_weights_key(key: str) -> bool:
    """facefind/<rig>/weights exactly (not weights/latest, not a recording's .../header)."""
    parts = str(key).split("/")
    return len(parts) == 3 and parts[0] == ROOT and parts[2] == WEIGHTS


def is_transitions_key(key: str) -> bool:
    """facefind/<rig>/transitions/<actor> (and the recording's mirror topics below it)."""
    parts = str(key).split("/")
    return len(parts) >= 3 and parts[0] == ROOT and parts[2] == TRANSITIONS
