"""`facefind replay` and `facefind inspect`: put a recording back on the bus, or look inside it.

replay: the bus messages of a recording (channels of message encoding msgpack or raw bytes; the recorder's
JSON mirrors and events stay out) go back out on their original keys, byte for byte, in file order, with the
original log-time gaps (`--speed k` divides them, `--speed 0`/`--fast` drops them), filtered by topic and
time range. Each key gets a publisher with its kind's QoS (bus.QOS). Weights: the recorder keeps every
version's header (facefind.WeightsHeader on `<weights key>/header`) but the tensors only at intervals, so
replay re-publishes the versions recorded in full, skips the header-only ones, never sends a message that
does not decode as Weights, and says which versions were which (`facefind inspect` lists them too).

replay --train: training from a recording. With `--run-dir DIR` it starts its own router and a
`services.learner` (the same command line `facefind up` runs) and replays the recording's transitions into
it; without, it feeds a learner already on the bus. Either way it paces by the learner's ingest credit with
the rule actors use (transport/credit.py): the learner's Stats say how many transitions it can use
(`wanted_transitions`) and how many it has (`inserted`), and a segment goes out only while the steps sent
and not yet inserted stay below wanted - inserted, so the learner's inbox never overflows and a fast replay
trains at the learner's pace.

inspect: channels, counts, rates, time span, recorder drops, episodes (EpisodeStats) and success rate over
time, for finished and truncated files alike (readers stop at the first incomplete record and say how many
messages they recovered); `--episode N --out DIR` renders one episode's frames with actions and rewards as a
PNG strip and a GIF (the paper's Fig. 8); `--recover OUT` writes a clean, finished copy of a truncated file.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import signal
import sys
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facefind_common.recording import mcaplog
from facefind_common.recording.episodes import (  # noqa: F401 - EpisodeFrames, annotated_frames: also ops.find's
    EpisodeFrames,
    annotated_frames,
    episode_strip,
    join_segments,
)
from facefind_common.recording.mcaplog import GENERIC_ENCODING, LoggedMessage
from facefind_common.transport import keys, wire
from facefind_common.transport.credit import IngestCredit
from facefind_common.utils.net import free_port

BUS_ENCODINGS = ("msgpack", GENERIC_ENCODING)  # what travelled on the bus; JSON channels are recorder-made
HEADER_SUFFIX = keys.weights_header_topic("")  # "/header": <weights key>/header, the WeightsHeader records


class ReplayError(RuntimeError):
    """A replay that cannot go on (no learner, a learner that went away, an unusable recording)."""


# ---------------------------------------------------------------------------------------------------------
# Files


def recording_files(paths: str | Path | Iterable[str | Path]) -> list[Path]:
    """The files named, and the .mcap files of run or recording folders named (report.recording_files)."""
    from facefind_common.recording.mcaplog import recording_files as files_of

    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    return [f for p in paths for f in files_of(Path(p))]


def file_overview(path: Path) -> tuple[set[str], int | None]:
    """(topics of bus channels, first log time) of one file: from the summary section when the file is
    finished (instant), else by a scan (a truncated file has no summary)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            topics = {c.topic for c in summary.channels.values() if c.message_encoding in BUS_ENCODINGS}
            start = summary.statistics.message_start_time if summary.statistics.message_count else None
            return topics, start
    except Exception:  # truncated or odd: fall back to the scan, which stops cleanly
        pass
    s = mcaplog.summarize(path)
    return {c["topic"] for c in s["channels"] if c["message_encoding"] in BUS_ENCODINGS}, s["start_ns"]


def topic_matcher(patterns: Iterable[str]) -> Callable[[str], bool]:
    """A topic matches a pattern that is a glob (fnmatch: * spans slashes) or a Zenoh key expression that
    includes it. No patterns: everything matches."""
    import zenoh

    patterns = list(patterns)
    if not patterns:
        return lambda topic: True
    exprs = []
    for p in patterns:
        try:
            exprs.append(zenoh.KeyExpr(p))
        except Exception:  # not a key expression ("*transitions*"): a glob only
            exprs.append(None)

    def match(topic: str) -> bool:
        return any(fnmatch.fnmatchcase(topic, p) or (k is not None and k.includes(topic))
                   for p, k in zip(patterns, exprs, strict=True))

    return match


def bus_messages(files: list[Path], topics: Iterable[str] = (), start_s: float | None = None,
                 end_s: float | None = None) -> tuple[list[str], Callable[[], Iterator[LoggedMessage]]]:
    """(selected topics, a function iterating their messages in file order) with log time in [start, end)
    seconds from the first file's start. A selected weights key brings its header records along (schema
    facefind.WeightsHeader, JSON): not bus messages, but what says which versions went out."""
    match = topic_matcher(topics)
    selected: set[str] = set()
    origin = None
    for path in files:
        file_topics, start = file_overview(path)
        selected |= {t for t in file_topics if match(t)}
        if origin is None:
            origin = start
    origin = origin or 0
    start_ns = None if start_s is None else origin + int(start_s * 1e9)
    end_ns = None if end_s is None else origin + int(end_s * 1e9)

    # Header records of every weights key the patterns select, also one whose tensors no file holds.
    headers = {keys.weights_header_topic(keys.weights_key(rig)) for rig in wire.RIGS if match(keys.weights_key(rig))}

    def messages() -> Iterator[LoggedMessage]:
        for path in files:
            for m in mcaplog.iter_messages(path, selected | headers, start_ns, end_ns):
                if m.message_encoding in BUS_ENCODINGS or m.schema_name == mcaplog.WEIGHTS_HEADER_SCHEMA_NAME:
                    yield m

    return sorted(selected), messages


# ---------------------------------------------------------------------------------------------------------
# Replay


def paced(messages: Iterable[LoggedMessage], speed: float, *, clock: Callable[[], float] = time.monotonic,
          sleep: Callable[[float], None] = time.sleep, stop: threading.Event | None = None
          ) -> Iterator[LoggedMessage]:
    """Yields each message once its log-time offset from the first, divided by `speed`, has passed on
    `clock`; `speed` 0: at once. Messages behind schedule go at once (no catching up by skipping)."""
    if speed < 0 or not math.isfinite(speed):
        raise ValueError(f"speed must be a finite number >= 0, got {speed}")
    t0_wall: float | None = None
    t0_log = 0
    for m in messages:
        if speed > 0:
            if t0_wall is None:
                t0_wall, t0_log = clock(), m.log_time
            due = t0_wall + (m.log_time - t0_log) / 1e9 / speed
            while (delay := due - clock()) > 0:
                if stop is not None and stop.is_set():
                    return
                sleep(min(delay, 0.1))
        if stop is not None and stop.is_set():
            return
        yield m


class LearnerCredit:
    """Paces transitions by a learner's ingest credit (module doc). `acquire(n)` returns once `n` more
    steps may go out; ReplayError when the learner is absent or silent for `timeout_s`."""

    def __init__(self, session: Any, rig: str, *, timeout_s: float = 30.0,
                 abort: Callable[[], str | None] | None = None):
        from facefind_common.transport import bus

        self.rig = rig
        self.timeout_s = timeout_s
        self.abort = abort  # polled while waiting: a reason to give up at once (e.g. our learner exited)
        self.counter = wire.DecodeCounter()
        self._stats = bus.Inbox(session, bus.stats_key(rig, "learner"), capacity=16, expect=wire.Stats,
                                counter=self.counter)
        self.members = bus.Membership(session, rig)
        self.values: dict[str, Any] = {}  # the learner's latest stats
        self.run: str | None = None
        self.wanted: int | None = None
        self.inserted = 0
        self.inserted0 = 0  # the learner's `inserted` when we started feeding this incarnation
        self.sent = 0  # steps sent to this incarnation
        self.sent_total = 0
        self.throttled_s = 0.0
        self.credit = IngestCredit(split=False)  # the one credit rule (transport/credit.py); we feed alone
        self._last_stats = time.monotonic()

    def _take(self, msg: wire.Stats) -> None:
        v = msg.values
        if not IngestCredit.carries_credit(v):
            return
        self.values = v
        self._last_stats = time.monotonic()
        run = str(v.get("run", ""))
        if run != self.run:  # first reading, or a restarted learner (a new incarnation counts from 0)
            self.run, self.inserted0, self.sent = run, int(v["inserted"]), 0
        self.wanted, self.inserted = int(v["wanted_transitions"]), int(v["inserted"])
        # Sent to this incarnation and not inserted yet: the learner's `inserted` cannot count it.
        self.credit.read(v, pending=max(0, self.inserted0 + self.sent - self.inserted))

    def poll(self, timeout: float) -> None:
        first = self._stats.get(timeout)
        for msg in ([first] if first is not None else []) + self._stats.drain():
            self._take(msg)

    def present(self) -> bool:
        return "learner" in self.members.live

    def allowed(self) -> bool:
        return self.present() and self.credit.allows()

    def _check_alive(self, since: float) -> None:
        reason = self.abort() if self.abort is not None else None
        if reason:
            raise ReplayError(reason)
        now = time.monotonic()
        if now - since > self.timeout_s and (not self.present() or now - self._last_stats > self.timeout_s):
            what = "no learner on the bus" if not self.present() else "no learner stats"
            raise ReplayError(f"{what} for {self.timeout_s:.0f} s (rig {self.rig})")

    def wait_ready(self, stop: threading.Event | None = None) -> bool:
        """Waits for the learner's token and first stats; False if stopped."""
        t0 = time.monotonic()
        while not (self.present() and self.wanted is not None):
            if stop is not None and stop.is_set():
                return False
            self._check_alive(t0)
            self.poll(0.05)
        return True

    def acquire(self, n_steps: int, stop: threading.Event | None = None) -> bool:
        t0 = time.monotonic()
        self.poll(0.0)
        while not self.allowed():
            if stop is not None and stop.is_set():
                return False
            self._check_alive(t0)
            self.poll(0.05)
        self.throttled_s += time.monotonic() - t0
        self.credit.spend(n_steps)
        self.sent += n_steps
        self.sent_total += n_steps
        return True

    def wait_caught_up(self, timeout: float, idle: bool, stop: threading.Event | None = None) -> bool:
        """Waits until the learner has inserted everything sent (and, if `idle`, stopped updating: its
        replay-ratio budget is spent). False after `timeout`.

        Idle is judged on a stats message whose predecessor already showed everything inserted: the learner
        sizes its updates before it drains its inbox, so the stats of the loop that ingested the last
        segment can show no updates while that segment's budget is still to come."""
        deadline = time.monotonic() + timeout
        inserted_before = False
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            first = self._stats.get(0.1)
            for msg in ([first] if first is not None else []) + self._stats.drain():
                self._take(msg)
                inserted = self.inserted - self.inserted0 >= self.sent
                updating = float(self.values.get("updates_per_s", 0.0)) > 0.0
                if inserted and (not idle or (inserted_before and not updating)):
                    return True
                inserted_before = inserted
        return False

    def close(self) -> None:
        self._stats.close()
        self.members.close()


@dataclass
class WeightsVersions:
    """What a recording holds of one weights key: every version's header, and the versions there in full."""

    headers: dict[tuple[str, int], dict] = field(default_factory=dict)  # (run, version) -> header record
    full: list[tuple[str, int]] = field(default_factory=list)  # in file order, decodable Weights
    broken: int = 0  # full messages that do not decode as Weights (never re-published)

    def take_header(self, data: bytes) -> None:
        try:
            h = json.loads(data)
            self.headers[(str(h["run"]), int(h["version"]))] = h
        except (ValueError, KeyError, TypeError):
            self.broken += 1

    def take_full(self, data: bytes) -> wire.Weights | None:
        try:
            msg = wire.decode(data, expect=wire.Weights)
        except wire.WireError:
            self.broken += 1
            return None
        self.full.append((msg.run, msg.version))
        return msg

    def header_only(self) -> list[tuple[str, int]]:
        full = set(self.full)
        return sorted(v for v in self.headers if v not in full)

    def describe(self, topic: str, verb: str = "in full") -> str:
        def versions(vs: list[tuple[str, int]]) -> str:
            runs = {r for r, _ in vs}
            shown = [f"{v}" if len(runs) == 1 else f"{r}:{v}" for r, v in vs[:12]]
            return ", ".join(shown) + (f", ... ({len(vs)})" if len(vs) > 12 else "")

        full = sorted(set(self.full))
        only = self.header_only()
        seen = len(set(self.headers) | set(full))
        text = (f"{topic}: {seen} versions recorded; {len(full)} {verb}" + (f" ({versions(full)})" if full else "")
                + f"; {len(only)} header-only, not re-publishable" + (f" ({versions(only)})" if only else ""))
        return text + (f"; {self.broken} undecodable, skipped" if self.broken else "")


def weights_in(files: list[Path]) -> dict[str, WeightsVersions]:
    """Per weights key of the recording: its versions, from the header records and the full messages."""
    out: dict[str, WeightsVersions] = {}
    for path in files:
        for m in mcaplog.iter_messages(path):  # a topic filter would not save the decompression
            if m.schema_name == mcaplog.WEIGHTS_HEADER_SCHEMA_NAME and m.topic.endswith(HEADER_SUFFIX):
                out.setdefault(m.topic[:-len(HEADER_SUFFIX)], WeightsVersions()).take_header(m.data)
            elif m.message_encoding in BUS_ENCODINGS and keys.is_weights_key(m.topic):
                out.setdefault(m.topic, WeightsVersions()).take_full(m.data)
    return out


@dataclass
class ReplayReport:
    published: int = 0
    bytes: int = 0
    steps: int = 0  # transitions steps
    by_topic: Counter = field(default_factory=Counter)
    topics: list[str] = field(default_factory=list)
    unmatched: list[str] = field(default_factory=list)  # topics nobody subscribed to when replay began
    weights: dict[str, WeightsVersions] = field(default_factory=dict)  # per weights key: re-published, header-only
    wall_s: float = 0.0
    stopped: bool = False


def _publisher(session: Any, key: str, keep_order: bool) -> Any:
    import zenoh

    from facefind_common.transport import bus

    if keep_order:  # one priority queue, nothing dropped: Zenoh then delivers across keys in put order
        return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                         priority=zenoh.Priority.DATA)
    try:
        return bus.declare_publisher(session, key)
    except (ValueError, KeyError):  # not a facefind/<rig>/<kind> key, or a kind without a QoS entry
        return session.declare_publisher(key)


def replay(session: Any, files: list[Path], *, topics: Iterable[str] = (), start_s: float | None = None,
           end_s: float | None = None, speed: float = 1.0, loops: int = 1, credit: LearnerCredit | None = None,
           wait_s: float = 2.0, keep_order: bool = False, stop: threading.Event | None = None,
           clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> ReplayReport:
    """Publishes the recording's bus messages on `session` (see module doc). With `credit`, transitions
    wait for the learner's credit. Publishers are declared first and given `wait_s` to find subscribers.

    Order: Zenoh keeps put order per key and priority. Keys of different kinds have different priorities
    (bus.QOS: stats go DATA_LOW, weights DATA_HIGH...), so a higher-priority message may overtake a lower
    one put just before it; `keep_order` publishes everything at one priority with BLOCK instead."""
    from facefind_common.transport import bus

    report = ReplayReport()
    selected, messages = bus_messages(files, topics, start_s, end_s)
    report.topics = selected
    publishers = {t: _publisher(session, t, keep_order) for t in selected}
    deadline = time.monotonic() + wait_s
    for t, pub in publishers.items():
        if not bus.wait_for_subscribers(pub, max(0.0, deadline - time.monotonic())):
            report.unmatched.append(t)
    t0 = time.monotonic()
    try:
        for _ in range(loops):
            for m in paced(messages(), speed, clock=clock, sleep=sleep, stop=stop):
                if m.schema_name == mcaplog.WEIGHTS_HEADER_SCHEMA_NAME:  # not a bus message: what went out
                    report.weights.setdefault(m.topic[:-len(HEADER_SUFFIX)], WeightsVersions()).take_header(m.data)
                    continue
                if (keys.is_weights_key(m.topic) and m.message_encoding in BUS_ENCODINGS
                        and report.weights.setdefault(m.topic, WeightsVersions()).take_full(m.data) is None):
                    continue  # never send a broken Weights
                if credit is not None and keys.is_transitions_key(m.topic):
                    try:
                        n_steps = wire.decode(m.data, expect=wire.Transitions).n_steps
                    except wire.WireError:
                        n_steps = 0  # sent anyway (an exact replay); the learner counts it as refused
                    if not credit.acquire(n_steps, stop):
                        break
                    report.steps += n_steps
                publishers[m.topic].put(m.data)
                report.published += 1
                report.bytes += len(m.data)
                report.by_topic[m.topic] += 1
            if stop is not None and stop.is_set():
                break
    finally:
        report.stopped = stop is not None and stop.is_set()
        report.wall_s = time.monotonic() - t0
        for pub in publishers.values():
            pub.undeclare()
    return report



def recorded_rigs(files: list[Path]) -> set[str]:
    rigs = set()
    for path in files:
        for topic in file_overview(path)[0]:
            parsed = keys.split_key(topic)
            if parsed is not None and parsed[1] == keys.TRANSITIONS:
                rigs.add(parsed[0])
    return rigs


def _replay_command(args: argparse.Namespace) -> int:
    import zenoh

    files = recording_files(args.file)
    if not _all_mcap(files, "replay"):  # before the session: a bad file will not get better by connecting
        return 2
    speed = 0.0 if args.fast else args.speed
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _replay_or_train(args, files, speed, stop)
    except zenoh.ZError as e:
        print(f"facefind replay: Zenoh: {e}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _all_mcap(files: list[Path], command: str) -> bool:
    """The files of named folders, checked as the parser checked named files (ops.cliargs.check_mcap)."""
    from facefind_common.utils.cliargs import check_mcap

    for f in files:
        try:
            check_mcap(f)
        except ValueError as e:
            print(f"facefind {command}: error: {e}", file=sys.stderr)
            return False
    return True


def _replay_or_train(args: argparse.Namespace, files: list[Path], speed: float | None, stop: threading.Event
                     ) -> int:
    from facefind_common.transport import bus

    if not args.train:
        if args.run_dir is not None or args.set:
            print("facefind replay: --run-dir and --set need --train", file=sys.stderr)
            return 2
        with _open(args) as session:
            report = replay(session, files, topics=args.topic, start_s=args.start, end_s=args.end,
                            speed=1.0 if speed is None else speed, loops=args.loop, wait_s=args.wait,
                            keep_order=args.keep_order, stop=stop)
            stop.wait(args.linger)  # puts are queued, not sent: let them leave before the session closes
        _print_report(report)
        return 0 if report.published or not report.topics else 1
    rigs = {args.rig} if args.rig else recorded_rigs(files)
    if len(rigs) != 1:
        print(f"facefind replay --train: the recording has transitions of rigs {sorted(rigs) or 'none'}; "
              "pass --rig", file=sys.stderr)
        return 2
    rig = rigs.pop()
    topics = [bus.transitions_key(rig)]  # only experience goes to the learner
    if args.topic:
        match = topic_matcher(args.topic)
        topics = [t for t in sorted(set().union(*(file_overview(f)[0] for f in files)))
                  if (p := keys.split_key(t)) is not None and p[:2] == (rig, keys.TRANSITIONS) and match(t)]
        if not topics:
            print("facefind replay --train: no transitions topic matches --topic", file=sys.stderr)
            return 2
    return _train(args, files, rig, topics, 0.0 if speed is None else speed, stop)


def _train(args: argparse.Namespace, files: list[Path], rig: str, topics: list[str], speed: float,
           stop: threading.Event) -> int:
    from facefind_common.transport import bus
    from facefind_common.utils.procs import Child, service_argv, stop_all

    children: list[Child] = []
    try:
        if args.run_dir is not None:
            endpoint = f"tcp/127.0.0.1:{args.port or free_port()}"
            logs = args.run_dir / "logs"
            logs.mkdir(parents=True, exist_ok=True)
            children.append(Child("router", service_argv("services.router", "--listen", endpoint),
                                  logs / "router.log"))
            learner_argv = service_argv("services.learner", "--rig", rig, "--connect", endpoint, "--run-dir",
                                        str(args.run_dir), *[x for s in args.set or [] for x in ("--set", s)])
            children.append(Child("learner", learner_argv, logs / "learner.log"))
            connect, mode = [endpoint], "client"
            print(f"replay --train: router {endpoint}, learner logs in {logs}", flush=True)
        else:
            connect, mode = args.connect or ["tcp/127.0.0.1:7447"], args.mode
        with bus.open_session(mode, connect=connect, connect_timeout_s=20, role="actor") as session:
            def exited() -> str | None:
                dead = [c.name for c in children if not c.alive]
                return f"{', '.join(dead)} exited" if dead else None

            credit = LearnerCredit(session, rig, timeout_s=args.learner_timeout, abort=exited)
            try:
                if not credit.wait_ready(stop):
                    return 130
                print(f"replay --train: learner {credit.run} ready, wants {credit.wanted} transitions", flush=True)
                report = replay(session, files, topics=topics, start_s=args.start, end_s=args.end, speed=speed,
                                loops=args.loop, credit=credit, wait_s=args.wait, stop=stop)
                own = bool(children)
                caught_up = credit.wait_caught_up(args.learner_timeout, idle=own, stop=stop)
                _print_report(report)
                v = credit.values
                print(f"replay --train: {report.steps} steps sent, learner inserted "
                      f"{credit.inserted - credit.inserted0}, updates {v.get('updates')}, loss {v.get('loss')}, "
                      f"waited for credit {credit.throttled_s:.1f} s"
                      + ("" if caught_up else " (learner had not caught up when we stopped waiting)"), flush=True)
            finally:
                credit.close()
        return 0
    except ReplayError as e:
        dead = [c for c in children if not c.alive]
        print(f"facefind replay --train: {e}" + "".join(
            f"\n{c.name} exited (rc {c.proc.returncode}); its log:\n{c.tail()}" for c in dead), file=sys.stderr)
        return 1
    finally:
        # The learner checkpoints on SIGTERM; the router goes last.
        stop_all([c for c in children if c.name != "router"], timeout=60)
        stop_all([c for c in children if c.name == "router"], timeout=5)
        learner = next((c for c in children if c.name == "learner"), None)
        if learner is not None and learner.proc.returncode == 0:
            print(f"replay --train: run folder {args.run_dir} (checkpoint in {args.run_dir / 'checkpoint'})")


def _open(args: argparse.Namespace) -> Any:
    from facefind_common.transport import bus

    if args.mode == "client":
        return bus.open_session("client", connect=args.connect or ["tcp/127.0.0.1:7447"], role="actor")
    return bus.open_session("peer", connect=args.connect or [], listen=args.listen or [], role="actor")


def _print_report(report: ReplayReport) -> None:
    print(f"replay: {report.published} messages ({report.bytes / 1e6:.1f} MB) on {len(report.by_topic)} of "
          f"{len(report.topics)} topics in {report.wall_s:.1f} s" + (" (stopped)" if report.stopped else ""))
    if report.unmatched:
        print(f"replay: no subscriber when replay began for: {', '.join(report.unmatched[:10])}"
              + (" ..." if len(report.unmatched) > 10 else ""))
    for topic, versions in sorted(report.weights.items()):
        print(f"replay: weights {versions.describe(topic, 're-published in full')}")


def _at_least_one(value: str) -> int:
    from facefind_common.utils.cliargs import positive_int

    return positive_int(value)


def add_replay_parser(sub: Any) -> argparse.ArgumentParser:
    """Registers `facefind replay` on an argparse subparsers object."""
    r = sub.add_parser("replay", help="re-publish a recording onto Zenoh (optionally: train a learner from it)",
                       description=__doc__.split("\n\n")[1])
    from facefind_common.rl import args as rl_args
    from facefind_common.utils import cliargs

    r.add_argument("file", nargs="+", type=cliargs.recording, help=".mcap file(s), or a recording folder")
    r.add_argument("--connect", action="append", type=cliargs.endpoint, default=None,
                   help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    r.add_argument("--listen", action="append", type=cliargs.endpoint, default=None,
                   help="peer mode: endpoint to listen on")
    r.add_argument("--mode", choices=["client", "peer"], default="client")
    r.add_argument("--speed", type=cliargs.number_in(0.0, what="a speed factor"), default=None,
                   help="x k the original timing (default 1; 0: fast)")
    r.add_argument("--fast", action="store_true", help="as fast as possible (= --speed 0)")
    r.add_argument("--topic", action="append", default=[], help="glob or key expression (repeatable)")
    r.add_argument("--start", type=float, default=None, metavar="S", help="from S seconds after the file start")
    r.add_argument("--end", type=float, default=None, metavar="S", help="until S seconds after the file start")
    r.add_argument("--keep-order", action="store_true",
                   help="one priority for all keys, so no kind overtakes another (default: each kind's QoS)")
    r.add_argument("--loop", type=_at_least_one, default=1, help="replay this many times")
    r.add_argument("--wait", type=float, default=2.0, metavar="S", help="time publishers get to find subscribers")
    r.add_argument("--linger", type=float, default=0.5, metavar="S", help="before closing, let puts go out")
    r.add_argument("--train", action="store_true", help="feed the transitions to a learner, paced by its credit")
    r.add_argument("--run-dir", type=Path, default=None, help="--train: start a router + learner on this run dir")
    r.add_argument("--rig", choices=wire.RIGS, default=None, help="--train: the rig (default: the recording's)")
    r.add_argument("--set", action="append", type=rl_args.dqn_override, metavar="KEY=VALUE",
                   help="--train: learner DQNConfig override")
    r.add_argument("--port", type=cliargs.port, default=None,
                   help="--train --run-dir: router port (default: a free one)")
    r.add_argument("--learner-timeout", type=float, default=60.0, metavar="S",
                   help="--train: give up when the learner is absent this long")
    r.set_defaults(func=_replay_command)
    return r


# ---------------------------------------------------------------------------------------------------------
# Inspect


@dataclass(frozen=True)
class EpisodeRow:
    log_time: int
    rig: str
    actor: str
    episode: int
    steps: int
    episode_return: float
    success: bool


def episodes_of(files: list[Path], counter: wire.DecodeCounter | None = None) -> list[EpisodeRow]:
    """Every EpisodeStats message of the recording (invalid ones are counted in `counter` and skipped)."""
    counter = counter or wire.DecodeCounter()
    rows = []
    for path in files:
        for m in mcaplog.iter_messages(path):
            if m.schema_name != wire.EpisodeStats.TYPE:
                continue
            msg = counter.decode(m.data, expect=wire.EpisodeStats)
            if msg is not None:
                rows.append(EpisodeRow(m.log_time, msg.rig, msg.actor, msg.episode, msg.steps, msg.episode_return,
                                       msg.success))
    return rows


def success_over_time(rows: list[EpisodeRow], start_ns: int, end_ns: int, buckets: int) -> list[dict[str, Any]]:
    """Episodes per equal slice of [start, end) and their success rate (None for an empty slice)."""
    span = max(end_ns - start_ns, 1)
    n = [0] * buckets
    ok = [0] * buckets
    for r in rows:
        b = min(buckets - 1, max(0, (r.log_time - start_ns) * buckets // span))
        n[b] += 1
        ok[b] += r.success
    return [{"start_s": span * b / buckets / 1e9, "end_s": span * (b + 1) / buckets / 1e9, "episodes": n[b],
             "success_rate": ok[b] / n[b] if n[b] else None} for b in range(buckets)]


def inspect_recording(files: list[Path], buckets: int = 10) -> dict[str, Any]:
    summaries = [mcaplog.summarize(p) for p in files]
    counter = wire.DecodeCounter()
    rows = episodes_of(files, counter)
    out: dict[str, Any] = {"files": summaries, "messages": sum(s["messages"] for s in summaries),
                           "truncated": [s["path"] for s in summaries if not s["finished"]]}
    per_actor = Counter(f"{r.rig}/{r.actor}" for r in rows)
    out["episodes"] = {
        "count": len(rows), "by_actor": dict(sorted(per_actor.items())),
        "success_rate": float(np.mean([r.success for r in rows])) if rows else None,
        "mean_steps": float(np.mean([r.steps for r in rows])) if rows else None,
        "mean_return": float(np.mean([r.episode_return for r in rows])) if rows else None,
        "invalid": sum(counter.rejected.values()),
        # over the episodes' own span: the first file record (an event) and the last (drops) would pad it
        "over_time": success_over_time(rows, min(r.log_time for r in rows), max(r.log_time for r in rows) + 1,
                                       buckets) if rows else [],
    }
    out["weights"] = {topic: {"versions": len(set(w.headers) | set(w.full)),
                              "full": [v for _, v in sorted(set(w.full))],
                              "header_only": [v for _, v in w.header_only()], "undecodable": w.broken,
                              "text": w.describe(topic)}
                      for topic, w in sorted(weights_in(files).items())}
    return out


def _ts(ns: int | None) -> str:
    if ns is None:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ns / 1e9)) + f".{ns % 1_000_000_000 // 1_000_000:03d}"


def format_inspection(info: dict[str, Any]) -> str:
    lines = []
    for s in info["files"]:
        state = ("finished" if s["finished"] else
                 f"TRUNCATED ({s['error'] or 'no footer'}); {s['messages']} messages recovered")
        lines.append(f"{s['path']}: {state}")
        lines.append(f"  {s['messages']} messages, {_ts(s['start_ns'])} -> {_ts(s['end_ns'])} "
                     f"({s['duration_s']:.1f} s), {s['chunks']} chunks ({', '.join(s['compression']) or '-'})")
        d = s["drops"]
        by = ", ".join(f"{t} {n}" for t, n in sorted(d["by_topic"].items(), key=lambda x: -x[1])[:5])
        lines.append(f"  recorder drops: {d['total']}" + (f" ({by})" if by else "") + f" [{d['source'] or 'none'}]")
        width = max((len(c["topic"]) for c in s["channels"]), default=5)
        lines.append(f"  {'topic':<{width}}  {'schema':<24}{'count':>8}{'rate/s':>9}{'MB':>9}")
        for c in s["channels"]:
            rate = f"{c['rate_hz']:.1f}" if c["rate_hz"] is not None else "-"
            lines.append(f"  {c['topic']:<{width}}  {str(c['schema']):<24}{c['count']:>8}{rate:>9}"
                         f"{c['bytes'] / 1e6:>9.2f}")
    for w in info.get("weights", {}).values():
        lines.append(f"weights {w['text']}")
    e = info["episodes"]
    if not e["count"]:
        lines.append("episodes: none recorded")
        return "\n".join(lines)
    actors = ", ".join(f"{a} {n}" for a, n in e["by_actor"].items())
    lines.append(f"episodes: {e['count']} ({actors}); success {e['success_rate']:.3f}, mean steps "
                 f"{e['mean_steps']:.2f}, mean return {e['mean_return']:.3f}"
                 + (f"; {e['invalid']} invalid skipped" if e["invalid"] else ""))
    lines.append("success over time:")
    for b in e["over_time"]:
        rate = b["success_rate"]
        bar = "#" * round(20 * rate) if rate is not None else ""
        shown = f"{rate:5.3f}" if rate is not None else "    -"
        lines.append(f"  {b['start_s']:8.1f} - {b['end_s']:8.1f} s  {b['episodes']:>6} episodes  {shown}  {bar}")
    return "\n".join(lines)


def find_episode(files: list[Path], episode: int, actor: str | None = None, rig: str | None = None
                 ) -> EpisodeFrames:
    """The frames of one episode, joined from its Transitions segments (a cut episode goes on in the next
    segment, which starts on the frame the previous one ended on). ValueError if it is missing or ambiguous."""
    segments: dict[tuple[str, str], list[wire.Transitions]] = defaultdict(list)
    for path in files:
        for m in mcaplog.iter_messages(path):
            if m.schema_name != wire.Transitions.TYPE:
                continue
            try:
                msg = wire.decode(m.data, expect=wire.Transitions)
            except wire.WireError:
                continue
            if msg.episode == episode and (actor is None or msg.actor == actor) and (rig is None or msg.rig == rig):
                segments[(msg.rig, msg.actor)].append(msg)
    if not segments:
        raise ValueError(f"no transitions of episode {episode}" + (f" of actor {actor}" if actor else ""))
    if len(segments) > 1:
        names = ", ".join(f"{r}/{a}" for r, a in sorted(segments))
        raise ValueError(f"episode {episode} exists for {names}; pass --actor (and --rig)")
    (rig_, actor_), segs = next(iter(segments.items()))
    # Follow the chain from step 0; an actor restarted mid-recording reuses episode numbers: first chain wins.
    by_start = {}
    for s in segs:
        by_start.setdefault(s.first_step, s)
    chain, step = [], 0
    while step in by_start:
        chain.append(by_start[step])
        step += chain[-1].n_steps
        if chain[-1].terminated[-1] or chain[-1].truncated[-1]:
            break
    if not chain:
        raise ValueError(f"episode {episode} of {rig_}/{actor_}: no segment starts at step 0")
    return join_segments(chain)


def export_episode(ep: EpisodeFrames, out_dir: Path, scale: int = 3, cols: int = 7, frame_ms: int = 600
                   ) -> dict[str, Path]:
    """Writes <out>/<rig>-<actor>-episode-<N>.png (a strip, `cols` frames a row), .gif and .json."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = out_dir / f"{ep.rig}-{ep.actor}-episode-{ep.episode}"
    images = annotated_frames(ep, scale)
    paths = {"png": stem.with_suffix(".png"), "gif": stem.with_suffix(".gif"), "json": stem.with_suffix(".json")}
    episode_strip(images, cols).save(paths["png"])
    images[0].save(paths["gif"], save_all=True, append_images=images[1:], duration=frame_ms, loop=0)
    paths["json"].write_text(json.dumps({
        "rig": ep.rig, "actor": ep.actor, "episode": ep.episode, "steps": len(ep.actions),
        "actions": [int(a) for a in ep.actions], "rewards": [float(r) for r in ep.rewards],
        "return": float(np.sum(ep.rewards)), "terminated": ep.terminated, "truncated": ep.truncated,
        "complete": ep.complete, "faces": None if ep.faces is None else
        [[None if not math.isfinite(v) else float(v) for v in row] for row in ep.faces],
    }, indent=1))
    return paths


def _inspect_command(args: argparse.Namespace) -> int:
    files = recording_files(args.file)
    if not _all_mcap(files, "inspect"):
        return 2
    if args.recover is not None:
        if len(files) != 1:
            print("facefind inspect --recover: name one file", file=sys.stderr)
            return 2
        n = mcaplog.recover(files[0], args.recover)
        print(f"recovered {n} messages from {files[0]} into {args.recover}")
        return 0
    if args.episode is not None:
        if args.out is None:
            print("facefind inspect --episode: --out DIR is required", file=sys.stderr)
            return 2
        try:
            ep = find_episode(files, args.episode, args.actor, args.rig)
        except ValueError as e:
            print(f"facefind inspect: {e}", file=sys.stderr)
            return 1
        paths = export_episode(ep, args.out, scale=args.scale, cols=args.cols)
        print(f"episode {ep.episode} of {ep.rig}/{ep.actor}: {len(ep.actions)} steps, return "
              f"{float(np.sum(ep.rewards)):+.2f}" + ("" if ep.complete else " (incomplete in the recording)")
              + f"\n  {paths['png']}\n  {paths['gif']}\n  {paths['json']}")
        return 0
    info = inspect_recording(files, args.buckets)
    print(json.dumps(info, indent=1, default=str) if args.json else format_inspection(info))
    return 0


def add_inspect_parser(sub: Any) -> argparse.ArgumentParser:
    """Registers `facefind inspect` on an argparse subparsers object."""
    i = sub.add_parser("inspect", help="summarise a recording; export an episode; recover a truncated file",
                       description=__doc__.split("\n\n")[3])
    from facefind_common.utils import cliargs

    i.add_argument("file", nargs="+", type=cliargs.recording, help=".mcap file(s), or a recording folder")
    i.add_argument("--json", action="store_true", help="the summary as JSON")
    i.add_argument("--buckets", type=_at_least_one, default=10, help="time slices for the success rate")
    i.add_argument("--episode", type=int, default=None, help="export this episode's frames (needs --out)")
    i.add_argument("--actor", default=None, help="--episode: the actor (when several have that episode)")
    i.add_argument("--rig", choices=wire.RIGS, default=None, help="--episode: the rig")
    i.add_argument("--out", type=Path, default=None, help="--episode: output folder")
    i.add_argument("--scale", type=cliargs.positive_int, default=3,
                   help="--episode: upscale factor of the 84x84 frames")
    i.add_argument("--cols", type=cliargs.positive_int, default=7, help="--episode: frames per row of the PNG strip")
    i.add_argument("--recover", type=Path, default=None, metavar="OUT", help="write a finished copy to OUT")
    i.set_defaults(func=_inspect_command)
    return i
