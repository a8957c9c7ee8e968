"""The Zenoh bus: sessions, and the few messaging patterns the services share.

The key space (every key, with its payload and direction) is defined once in transport/keys.py; its key
functions are re-exported here (bus.transitions_key, ...) for the services.

Congestion control, per key kind (`QOS`):
- transitions, episodes, eval, control: BLOCK. Experience is the learner's data and DROP discards it
  silently in the publisher's queue during a burst (bench/transport_wire.py: of a 3000-message burst over
  loopback DROP delivered 166 and 1667 in two runs, BLOCK all 3000); BLOCK turns a congested link into
  back-pressure on the actor instead. BLOCK is only safe because no subscriber here ever blocks Zenoh's
  receive thread (`Inbox` drops and counts when full): with a receiver blocked on a full FifoChannel, the
  path stalls and after transport/link/tx/queue/congestion_control/block/wait_before_close (5 s) Zenoh
  closes the link: 112 of 200 samples were lost and the receiver's liveliness token flapped.
- weights, stats: DROP. Only the newest matters, and a multi-MB weights message must never hold up a link;
  late or dropped weights are recovered with `fetch_latest_weights`.

Pitfalls of zenoh-python 1.10, each measured here:
- fork: a child forked from a process with an open session hangs in zenoh.open. Services start children
  with multiprocessing's "spawn" context (or fork before opening any session).
- exit: a plain Python callable as handler (Callback indirect=True, the default) runs on a non-daemon
  "pyo3-closure" thread; a process that exits without session.close() then hangs forever. Every helper
  here uses `zenoh.handlers.Callback(fn, indirect=False)` or a channel, and sessions are context managers.
- a FifoChannel subscriber whose channel is full makes session.close() fail ("close operation timed out")
  unless the subscriber is undeclared first.
- liveliness: a SIGKILLed process is noticed at once (the kernel closes its TCP socket); a hung or
  unreachable one only when its own *announced* lease expires. Sessions opened here announce LEASE_MS.
- a LivelinessToken or Publisher that is garbage-collected is undeclared: keep references.
- Publisher.matching_status is a MatchingStatus object (always truthy), not the bool the stubs say.
- a client whose router restarts reconnects by itself (connect/retry) and redeclares its subscriptions,
  publishers, queryables, liveliness tokens and liveliness subscribers: nothing to do in the services.
- payloads: ZBytes has no buffer protocol; sample.payload.to_bytes() copies (about 7 us for 150 kB).
"""

from __future__ import annotations

import json
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

from facefind_common.transport import keys
from facefind_common.transport.keys import (  # noqa: F401 - the key space, re-exported for the services
    ROOT,
    alive_key,
    control_key,
    episodes_key,
    eval_key,
    key_kind,
    membership_topic,
    stats_key,
    transitions_key,
    weights_key,
    weights_latest_key,
)
from facefind_common.transport.wire import DecodeCounter, Message, Weights

LEASE_MS = 3000  # a hung peer is noticed within this; keep-alives go every LEASE_MS / 4
CONNECT_TIMEOUT_S = 5.0  # how long a client's open() keeps trying to reach its router
MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class Qos:
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool = False  # send at once, not batched


_CC, _P = zenoh.CongestionControl, zenoh.Priority
QOS: dict[str, Qos] = {
    keys.TRANSITIONS: Qos(_CC.BLOCK, _P.DATA),
    keys.EPISODES: Qos(_CC.BLOCK, _P.DATA),
    keys.EVAL: Qos(_CC.BLOCK, _P.DATA),
    keys.WEIGHTS: Qos(_CC.DROP, _P.DATA_HIGH),
    keys.STATS: Qos(_CC.DROP, _P.DATA_LOW),
    keys.CONTROL: Qos(_CC.BLOCK, _P.INTERACTIVE_HIGH, express=True),  # never queued behind frames
}


def declare_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher with the congestion control and priority of its key's kind (QOS)."""
    qos = QOS[key_kind(key)]
    return session.declare_publisher(key, congestion_control=qos.congestion_control, priority=qos.priority,
                                     express=qos.express)


def wait_for_subscribers(publisher: zenoh.Publisher, timeout: float) -> bool:
    """Waits until some subscriber matches the publisher (a put before that reaches nobody); False after
    `timeout`. Note: Publisher.matching_status is a MatchingStatus object, always truthy; read .matching."""
    deadline = time.monotonic() + timeout
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)
    return True


# ---------------------------------------------------------------------------------------------------------
# Sessions


def session_config(mode: str = "peer", connect: Iterable[str] = (), listen: Iterable[str] = (),
                   scouting: bool = False, extra: dict[str, Any] | None = None, *, lease_ms: int = LEASE_MS,
                   connect_timeout_s: float = CONNECT_TIMEOUT_S, config_file: str | None = None) -> zenoh.Config:
    """A zenoh.Config with explicit endpoints. Multicast scouting is off unless asked for, and `listen` is
    always set (the peer default listens on every interface). `extra` maps config paths to values, e.g.
    {"transport/shared_memory/enabled": False}. `config_file`: a zenohd-style json5 file to start from (the
    router's auth and access control, facefind_common/transport/auth.py); the settings here go on top."""
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} not one of {MODES}")
    connect, listen = list(connect), list(listen)
    if mode == "router" and not listen:
        raise ValueError("a router needs a listen endpoint, e.g. tcp/127.0.0.1:7447")
    if mode == "client" and not connect:
        raise ValueError("a client needs a connect endpoint (its router)")
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    settings: dict[str, Any] = {
        "mode": mode,
        "connect/endpoints": connect,
        "listen/endpoints": listen,
        "scouting/multicast/enabled": scouting,
        "transport/link/tx/lease": int(lease_ms),
        "transport/link/tx/keep_alive": 4,
    }
    if not scouting:
        settings["scouting/delay"] = 0  # open() otherwise waits 500 ms for scouting answers
    if mode == "client":
        settings["connect/timeout_ms"] = int(connect_timeout_s * 1000)
    if mode == "client" or (mode == "router" and connect):
        # After its router (a router: its peer router) is lost a client retries every period (1 s doubling to
        # 4 s by default: up to 4 s after the router is back); 250 ms doubling to 1 s here. The retry object
        # goes in whole: its sub-keys are "unknown key" to insert_json5 in 1.10.
        settings["connect/retry"] = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
    settings.update(extra or {})
    for path, value in settings.items():
        config.insert_json5(path, json.dumps(value))
    return config


def open_session(mode: str = "peer", connect: Iterable[str] = (), listen: Iterable[str] = (),
                 scouting: bool = False, extra: dict[str, Any] | None = None, *, lease_ms: int = LEASE_MS,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S, role: str | None = None,
                 config_file: str | None = None) -> zenoh.Session:
    """Opens a session (see session_config). Use it as a context manager: `with open_session(...) as s:`.

    `role` (learner, actor, bridge, evaluator, recorder, operator): with a secrets folder configured
    ($FACEFIND_SECRETS) the session logs in as that role (usrpwd, and its TLS client certificate when the
    folder has one); without, nothing changes. Do not fork a process that holds an open session; start
    children with multiprocessing "spawn".
    """
    if role is not None:
        from facefind_common.transport.auth import client_settings

        extra = {**client_settings(role), **(extra or {})}
    return zenoh.open(session_config(mode, connect, listen, scouting, extra, lease_ms=lease_ms,
                                     connect_timeout_s=connect_timeout_s, config_file=config_file))


def run_router(listen: Iterable[str], *, stop: threading.Event | None = None, extra: dict[str, Any] | None = None,
               lease_ms: int = LEASE_MS, on_ready: Callable[[], None] | None = None,
               config_file: str | None = None, connect: Iterable[str] = ()) -> None:
    """A Python session in router mode, until `stop` is set or (in the main thread) SIGINT/SIGTERM.
    `config_file`: a zenohd-style json5 config (e.g. `facefind secrets init`'s router.json5: auth and access
    control); `listen` overrides its listen endpoints. `connect`: peer routers to mesh with (kept retrying
    while they are unreachable; docs/multihost.md)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with open_session("router", connect=connect, listen=listen, extra=extra, lease_ms=lease_ms,
                      config_file=config_file):
        if on_ready is not None:
            on_ready()
        while not stop.wait(0.2):
            pass


# ---------------------------------------------------------------------------------------------------------
# Subscriptions


class Inbox:
    """A bounded subscription that never blocks Zenoh: a direct callback queues (key, payload bytes) and the
    service decodes on its own thread with `get`/`drain`. When the queue is full the new sample is dropped
    and counted as "inbox_full" in `counter` (blocking instead would stall the link, see module doc).
    Memory is bounded by capacity x the largest payload (256 x 149 kB = 38 MB for 20-step Transitions).
    `admit(key, payload_bytes) -> bool`, if given, runs first on Zenoh's thread (keep it quick): False drops
    the sample unread (the learner's per-source quota and size limit; admit counts its own drops).
    """

    def __init__(self, session: zenoh.Session, key: str, *, capacity: int = 256,
                 expect: type[Message] | None = None, counter: DecodeCounter | None = None,
                 admit: Callable[[str, int], bool] | None = None):
        self.key = key
        self.expect = expect
        self.counter = counter or DecodeCounter()
        self.admit = admit
        self._queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=capacity)
        self._closed = False
        self._sub = session.declare_subscriber(key, zenoh.handlers.Callback(self._on_sample, indirect=False))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._closed or sample.kind != zenoh.SampleKind.PUT:
            return
        if self.admit is not None and not self.admit(str(sample.key_expr), len(sample.payload)):
            return
        if self._queue.full():  # drop before copying the payload (150 kB per transitions segment)
            self.counter.count("inbox_full", f"inbox {self.key} full")
            return
        try:
            self._queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))
        except queue.Full:
            self.counter.count("inbox_full", f"inbox {self.key} full")

    def get_raw(self, timeout: float | None = None) -> tuple[str, bytes] | None:
        """The next (key, payload), or None after `timeout` seconds (None: wait forever)."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def get(self, timeout: float | None = None) -> Message | None:
        """The next valid message, or None after `timeout`. Invalid payloads are counted and skipped."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self.get_raw(remaining)
            if item is None:
                return None
            msg = self.counter.decode(item[1], expect=self.expect)
            if msg is not None:
                return msg

    def drain(self, max_items: int | None = None) -> list[Message]:
        """Every valid message queued now (at most max_items), without waiting."""
        out: list[Message] = []
        while max_items is None or len(out) < max_items:
            try:
                _, payload = self._queue.get_nowait()
            except queue.Empty:
                break
            msg = self.counter.decode(payload, expect=self.expect)
            if msg is not None:
                out.append(msg)
        return out

    def qsize(self) -> int:
        return self._queue.qsize()

    def close(self) -> None:
        self._closed = True
        self._sub.undeclare()

    def __enter__(self) -> Inbox:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------------
# Weights: latest-only pub/sub plus a queryable for whoever joins late or missed one


def is_newer(candidate: Weights, current: Weights | None) -> bool:
    """Versions are monotonic within a learner run; a new run (a restarted learner) replaces any version."""
    return current is None or candidate.run != current.run or candidate.version > current.version


NOT_MODIFIED = b"not modified"  # weights/latest's error reply to a querier that has the current version
RATE_LIMITED = b"rate limited"  # ... to a querier past its full answers per second


@dataclass(frozen=True)
class AnswerLimits:
    """Full answers of a LatestQueryable. A querier names itself with the `id` parameter (fetch_latest_weights
    sends its session's zid; Zenoh tells a queryable nothing about who asks), so a sender cycling ids gets
    past its own bucket but not the total one: 8 full 3.5 MB weights answers per second at most, about 28 MB/s,
    where a flood of a few-byte queries drew 1.5 GB/s. A joiner needs one answer; weights go out on the
    weights key every publish_every updates anyway."""

    per_querier_rate: float = 1.0  # full answers per second per querier id
    per_querier_burst: float = 4.0
    total_rate: float = 8.0  # all queriers together
    total_burst: float = 16.0
    max_queriers: int = 1024  # buckets kept (least recently used go first)


class LatestQueryable:
    """Answers queries on `key` with the last payload `set()`; an error reply before the first one.

    A query with the parameter `have=<tag>` equal to the current payload's tag (WeightsPublisher: run:version)
    gets the small NOT_MODIFIED error reply; full answers are limited per querier (`id=<querier>`, else one
    shared "anonymous" bucket) and in total by `limits`: past them a RATE_LIMITED error reply. `counts`:
    full, not_modified, rate_limited, not_ready."""

    def __init__(self, session: zenoh.Session, key: str, limits: AnswerLimits | None = None):
        from facefind_common.utils.ratelimit import KeyedBuckets, TokenBucket

        self.key = key
        self.limits = limits or AnswerLimits()
        self._latest: tuple[bytes, str | None] | None = None
        self._per_querier = KeyedBuckets(self.limits.per_querier_rate, self.limits.per_querier_burst,
                                         self.limits.max_queriers)
        self._total = TokenBucket(self.limits.total_rate, self.limits.total_burst)
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {"full": 0, "not_modified": 0, "rate_limited": 0, "not_ready": 0}
        self._queryable = session.declare_queryable(key, zenoh.handlers.Callback(self._on_query, indirect=False))

    def set(self, payload: bytes, tag: str | None = None) -> None:
        self._latest = (payload, tag)  # one reference swap: atomic under the GIL

    def _count(self, what: str) -> None:
        with self._lock:
            self.counts[what] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        latest = self._latest
        if latest is None:
            self._count("not_ready")
            query.reply_err(b"nothing published yet")
            return
        payload, tag = latest
        try:
            params = query.parameters
            have, querier = params.get("have"), (params.get("id") or "anonymous")[:64]
        except Exception:  # noqa: BLE001 - parameters a sender made up: answer as to an anonymous querier
            have, querier = None, "anonymous"
        if tag is not None and have == tag:
            self._count("not_modified")
            query.reply_err(NOT_MODIFIED)
            return
        with self._lock:
            allowed = self._per_querier.take(querier) and self._total.take()
        if not allowed:
            self._count("rate_limited")
            query.reply_err(RATE_LIMITED)
            return
        self._count("full")
        query.reply(self.key, payload)

    def close(self) -> None:
        self._queryable.undeclare()


class WeightsPublisher:
    """Learner side: each Weights goes out on <rig>/weights (DROP, latest-only) and becomes the answer of
    <rig>/weights/latest."""

    def __init__(self, session: zenoh.Session, rig: str, limits: AnswerLimits | None = None):
        self._publisher = declare_publisher(session, weights_key(rig))
        self._latest = LatestQueryable(session, weights_latest_key(rig), limits)

    def wait_for_subscribers(self, timeout: float) -> bool:
        """True once a subscriber of the weights is known (a put before that reaches nobody)."""
        return wait_for_subscribers(self._publisher, timeout)

    def publish(self, weights: Weights) -> int:
        payload = weights.encode()
        self._latest.set(payload, weights_tag(weights))
        self._publisher.put(payload)
        return len(payload)

    @property
    def latest_counts(self) -> dict[str, int]:
        """weights/latest's replies so far: full, not_modified, rate_limited, not_ready."""
        return dict(self._latest.counts)

    def close(self) -> None:
        self._latest.close()
        self._publisher.undeclare()

    def __enter__(self) -> WeightsPublisher:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


class WeightsSubscriber:
    """Actor side: a RingChannel(1) subscription, so at most one (the newest) weights message is ever held,
    however slowly the actor polls. `poll()` returns weights newer than the last it returned, else None.

    Defence in depth behind the router's access control (docs/security.md): once it follows a learner run,
    weights of another run are taken only if the learner's liveliness token has left since that run was
    taken (a restarted learner, whose run id `<run>.<incarnation>` is new), or if no learner token was ever
    seen (nothing to follow). Others are refused and counted as "weights_run" in `counter` (actors' stats:
    wire/rejected/weights_run) and in `refused_runs`."""

    def __init__(self, session: zenoh.Session, rig: str, *, counter: DecodeCounter | None = None):
        self.counter = counter or DecodeCounter()
        self.current: Weights | None = None
        self.refused_runs = 0
        self._learner_seen = False
        self._learner_leaves = 0  # liveliness DELETEs of the learner's token seen by this subscriber
        self._leaves_when_followed = 0
        self._sub = session.declare_subscriber(weights_key(rig), zenoh.handlers.RingChannel(1))
        self._learner = session.liveliness().declare_subscriber(
            alive_key(rig, "learner"), zenoh.handlers.Callback(self._on_learner, indirect=False), history=True)

    def _on_learner(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._learner_seen = True
        else:
            self._learner_leaves += 1

    @property
    def learner_leaves(self) -> int:
        """How often the learner's liveliness token has left (a crash, a restart, a partition) so far."""
        return self._learner_leaves

    def offer(self, weights: Weights | None) -> Weights | None:
        """Takes `weights` (e.g. from fetch_latest_weights) if newer than the current and of the run it
        follows (or of a restarted learner's new run); returns it if so."""
        if weights is None or not is_newer(weights, self.current):
            return None
        if self.current is None or weights.run != self.current.run:
            leaves = self._learner_leaves
            if self.current is not None and self._learner_seen and leaves == self._leaves_when_followed:
                self.refused_runs += 1
                self.counter.count("weights_run", f"refused weights of run {weights.run!r}: following "
                                                  f"{self.current.run!r}, whose learner has not restarted")
                return None
            self._leaves_when_followed = leaves
        self.current = weights
        return weights

    def poll(self) -> Weights | None:
        sample = self._sub.try_recv()
        if sample is None:
            return None
        return self.offer(self.counter.decode(sample.payload.to_bytes(), expect=Weights))

    def close(self) -> None:
        self._learner.undeclare()
        self._sub.undeclare()

    def __enter__(self) -> WeightsSubscriber:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def weights_tag(weights: Weights) -> str:
    """What a querier that holds `weights` sends as `have`: 'run:version'."""
    return f"{weights.run}:{weights.version}"


def fetch_latest_weights(session: zenoh.Session, rig: str, timeout: float = 2.0,
                         counter: DecodeCounter | None = None, have: Weights | None = None) -> Weights | None:
    """Asks <rig>/weights/latest; the newest valid answer, or None when nobody has weights within timeout
    (or, with `have`, when the learner's are still those: a small "not modified" reply, no 3.5 MB)."""
    counter = counter or DecodeCounter()
    best: Weights | None = None
    params = f"id={session.info.zid()}" + ("" if have is None else f";have={weights_tag(have)}")
    for reply in session.get(f"{weights_latest_key(rig)}?{params}", timeout=timeout):
        if reply.ok is None:
            continue  # the learner has not published yet
        weights = counter.decode(reply.ok.payload.to_bytes(), expect=Weights)
        if weights is not None and (best is None or weights.version > best.version):
            best = weights
    return best


# ---------------------------------------------------------------------------------------------------------
# Liveliness


def declare_alive(session: zenoh.Session, rig: str, component: str) -> zenoh.LivelinessToken:
    """This component's liveliness token: it vanishes when the session closes, the process dies (at once)
    or hangs (after the lease). Keep a reference: a dropped token is undeclared. Component ids must be
    unique per rig."""
    return session.liveliness().declare_token(alive_key(rig, component))


@dataclass(frozen=True)
class MemberEvent:
    component: str
    joined: bool  # False: left
    time: float  # time.time() when this process saw it


class Membership:
    """The live set of a rig's components, from a liveliness subscriber with history (so members already
    present are reported at once). Keeps the last `max_events` joins/leaves. `on_change` runs on Zenoh's
    receive thread: keep it quick."""

    def __init__(self, session: zenoh.Session, rig: str, *,
                 on_change: Callable[[MemberEvent], None] | None = None, max_events: int = 1000):
        self._live: dict[str, float] = {}
        self._events: deque[MemberEvent] = deque(maxlen=max_events)
        self._changed = threading.Condition()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(
            alive_key(rig), zenoh.handlers.Callback(self._on_sample, indirect=False), history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        component = str(sample.key_expr).rsplit("/", 1)[-1]
        event = MemberEvent(component, sample.kind == zenoh.SampleKind.PUT, time.time())
        with self._changed:
            if event.joined:
                self._live[component] = event.time
            else:
                self._live.pop(component, None)
            self._events.append(event)
            self._changed.notify_all()
        if self._on_change is not None:
            self._on_change(event)

    @property
    def live(self) -> dict[str, float]:
        """component -> when it joined."""
        with self._changed:
            return dict(self._live)

    @property
    def events(self) -> list[MemberEvent]:
        with self._changed:
            return list(self._events)

    def wait_until(self, predicate: Callable[[set[str]], bool], timeout: float) -> bool:
        """Waits until predicate(live component ids) holds; False after `timeout` seconds."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(set(self._live)), timeout)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> Membership:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------------
