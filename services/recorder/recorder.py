"""The recorder: every message on the bus into MCAP files, exactly as it travelled, without ever slowing the bus.

    subscriber facefind/** (direct callback) --(key, bytes, receive time)--> McapLogWriter (own thread, bounded)
                                             \\--transitions/stats/episodes/eval--> mirror worker (bounded queue)
    liveliness subscriber facefind/** (history) --join/leave--> facefind/<rig>/membership events

The Zenoh callback does three cheap things: copy the payload, hand it to the writer (which queues it, or drops
and counts it when its backlog is full), and offer it to the mirror worker (again: queue or drop-and-count).
Nothing in it decodes, encodes, locks for long or waits, so a slow disk or a burst never pushes back on a BLOCK
publisher (bus module doc: a blocked receiver stalls the link and Zenoh closes it after 5 s).

Files: `<out>/<prefix>-NNNN.mcap`, prefix `<rig or all>-<start time>`, one channel per key expression,
message encoding msgpack, payloads byte-for-byte, one schema per wire type (wire.SCHEMAS), log time = receive
time, publish time = the message's "ts". The writer flushes every `flush_s` (a SIGKILL loses at most that),
rotates by size and age, and finishes the file on SIGTERM/SIGINT. A recorder restarted on the same `--out`
takes the newest prefix there and goes on numbering (the cut file is kept as it is, never overwritten).
`--max-total-mb` (default 2048; 0: off) deletes the oldest finished files of the prefix, never the open one
(counted, logged).

A sender cannot flood it (facefind_common/recording/budget.py): every key may add `--key-rate-mb-s` (1 MB/s,
bursts of `--key-burst-mb` 32 MB) and all keys together `--total-rate-mb-s` (8 MB/s); past that a message is
dropped before it is copied and counted on its key (`rate/dropped`, and in the file's drops records). Control,
eval and the weights key are not charged, and when the writer's backlog fills, the Foxglove mirrors go first,
control, eval, membership and weights headers last.

Weights (WeightsSlimmer, its own thread: decoding and hashing megabytes never runs on the Zenoh thread): every
message on `facefind/<rig>/weights` leaves its header (version, run, arch, dtype, epsilon, SHA-256 of the
tensors) as facefind.WeightsHeader JSON on `<key>/header`; its full bytes go on `<key>` itself only when
`weights_every_s` have passed since the last full one on that key (None: all). So the log lists every version
that reached the actors, `facefind replay` finds the full ones where they always were, and the 3.5 MB
messages cost at most one per interval. A payload that does not decode as Weights is recorded in full.

Foxglove mirrors (off with --no-mirrors), written by the worker thread off the Zenoh thread, with the live
view's topics and typed schemas (facefind_common/recording/foxglove_mirror.py), so one layout shows both:
- `<key>/image`: foxglove.CompressedImage, protobuf (JPEG quality 80: a quarter of PNG's size on disk for these
  frames; see docs/recording.md), `<key>/annotations`: foxglove.ImageAnnotations, protobuf (face box, centre,
  tau circle, action), and `<key>/step`: facefind.LiveStep JSON (no Q-values: the recorder runs no network),
  for every frame of every `mirror_every`-th Transitions segment.
  A segment carries no per-frame times, so its frames are laid out after the segment's receive time, spaced
  by the time since the previous segment on that key divided by the frame count (clamped): playback shows
  each segment at about the speed it was acted, one segment late.
- `<key>/plot`: the numeric values of Stats, EpisodeStats and EvalResult as flat JSON for the plot panel.

Its own health goes out every `stats_s` as Stats on `facefind/<rig>/stats/<id>` (written, written_per_s,
dropped, backlog, ...), with a liveliness token `facefind/<rig>/alive/<id>`; recording all rigs, on each rig.
Its log gets one progress line every `--progress-every` seconds (messages, MB written, drops, files).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import queue
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from facefind_common.recording.budget import ByteRates, RateConfig, is_charged
from facefind_common.recording.mcaplog import STEP_SCHEMA_NAME, WEIGHTS_HEADER_SCHEMA_NAME, McapLogConfig, McapLogWriter
from facefind_common.transport import bus, keys, wire
from facefind_common.utils.progress import DEFAULT_EVERY_S, ProgressLine, add_progress_flag

MIRRORED_KINDS = ("transitions", "stats", "episodes", "eval")
MIN_FRAME_GAP_NS = 1_000_000  # mirror frame spacing bounds (see module doc)
MAX_FRAME_GAP_NS = 200_000_000
FIRST_FRAME_GAP_NS = 50_000_000  # no previous segment on this key: assume 20 steps per second
# Mirrors in JPEG at the live view's quality (foxglove_mirror.JPEG_QUALITY), not PNG: 480 bytes a frame on
# disk instead of 1836 for the default run's 84x84 states (1/4), 22 KB instead of 104 KB for a 780x480
# camera frame; quality 80 stays within 1 grey level (PSNR 54 dB) of the frame, which the msgpack channel
# keeps exactly anyway (docs/recording.md).
MB = 1 << 20
DEFAULT_MAX_TOTAL_MB = 2048.0


@dataclass(frozen=True)
class RecorderConfig:
    out: Path = Path("recording")
    rig: str | None = None  # None: every rig
    component: str = "recorder"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()
    mode: str = "client"
    prefix: str | None = None  # file name prefix; default <rig or all>-<start time>
    mirrors: bool = True
    mirror_every: int = 1  # mirror the frames of every Nth Transitions segment per key
    mirror_queue: int = 64  # messages waiting for the mirror worker; past that they are not mirrored (counted)
    flush_s: float = 1.0
    rotate_mb: float | None = 1024.0  # None: never
    rotate_s: float | None = 3600.0  # None: never
    queue_messages: int = 10_000
    queue_mb: float = 512.0
    stats_s: float = 1.0
    # Full weights at most this often per key (None: every one). 120, not 60: at 3.2 MB a message (zstd) one a
    # minute is 194 MB/h, two thirds of the 300 MB/h budget of the default run (docs/recording.md).
    weights_every_s: float | None = 120.0
    # Retention budget of the prefix's files (None: keep everything). 2048 MB: about 7 hours of the default run
    # (docs/recording.md), and a flood can never fill the disk.
    max_total_mb: float | None = DEFAULT_MAX_TOTAL_MB
    # Byte rates (facefind_common/recording/budget.py): per key and in all, past them dropped and counted.
    key_rate_mb_s: float | None = 1.0
    key_burst_mb: float = 32.0  # > a 1000-step segment (7 MB) and an actor's start-up flush; < a 50 MB blob
    total_rate_mb_s: float | None = 8.0
    progress_every_s: float = DEFAULT_EVERY_S

    @property
    def key(self) -> str:
        return keys.everything(self.rig)

    @property
    def presence_rigs(self) -> tuple[str, ...]:
        """Rigs whose stats/alive keys carry this recorder: its own, or all when it records all."""
        return (self.rig,) if self.rig else wire.RIGS


class MirrorWorker:
    """Decodes and re-encodes for Foxglove on its own thread; `offer` (the Zenoh thread) never waits."""

    def __init__(self, writer: McapLogWriter, every: int, capacity: int):
        from foxglove.messages import CompressedImage, ImageAnnotations  # the mirrors only: --no-mirrors skips it

        from facefind_common.recording import foxglove_mirror

        self.fox = foxglove_mirror
        self.image_schema = foxglove_mirror.protobuf_schema(CompressedImage)
        self.annotations_schema = foxglove_mirror.protobuf_schema(ImageAnnotations)
        self.writer = writer
        self.every = max(1, every)
        self.counter = wire.DecodeCounter()
        self.offered = 0
        self.dropped = 0  # not mirrored: the queue was full
        self.mirrored = 0  # mirror messages handed to the writer
        self.errors = 0
        self._queue: queue.Queue[tuple[str, str, bytes, int] | None] = queue.Queue(maxsize=capacity)
        self._seen: dict[str, int] = {}  # transitions key -> segments offered (every Nth is mirrored)
        self._last_recv: dict[str, int] = {}  # transitions key -> receive time of the previous mirrored segment
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="mirror-worker", daemon=True)
        self._thread.start()

    def offer(self, kind: str, key: str, payload: bytes, recv_ns: int) -> None:
        with self._lock:
            if kind == "transitions":
                n = self._seen.get(key, 0)
                self._seen[key] = n + 1
                if n % self.every:
                    return
            self.offered += 1
        try:
            self._queue.put_nowait((kind, key, payload, recv_ns))
        except queue.Full:
            with self._lock:
                self.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._mirror(*item)
            except Exception:  # a bad message must never end the worker
                self.errors += 1

    def _mirror(self, kind: str, key: str, payload: bytes, recv_ns: int) -> None:
        msg = self.counter.decode(payload)
        if msg is None:
            return
        if isinstance(msg, wire.Transitions):
            self._mirror_frames(key, msg, recv_ns)
            return
        values = self.fox.plot_values(msg)
        if values is not None and self.writer.write_stats(self.fox.plot_topic(key), values, recv_ns=recv_ns):
            self.mirrored += 1

    def _mirror_frames(self, key: str, msg: wire.Transitions, recv_ns: int) -> None:
        """Per frame the live view's three messages (foxglove_mirror), on `<key>/image`, `/annotations` and
        `/step`: for facefind/<rig>/transitions/<src> exactly the live view's topics."""
        fox = self.fox
        rig = key.split("/")[1]
        image_topic, annotations_topic, step_topic = fox.frame_topics(key)
        n = len(msg.frames)
        previous = self._last_recv.get(key)
        self._last_recv[key] = recv_ns
        gap = FIRST_FRAME_GAP_NS if previous is None else (recv_ns - previous) // n
        gap = min(max(gap, MIN_FRAME_GAP_NS), MAX_FRAME_GAP_NS)
        for i in range(n):
            at = recv_ns + i * gap  # the frame's place in playback (header stamp and log time alike)
            ts = fox.timestamp(at)  # the image and its annotations share it (the image panel pairs them by it)
            written = (
                self.writer.write_protobuf(image_topic, fox.compressed_image(msg, i, ts)
                                           .encode(), *self.image_schema, publish_ns=msg.ts, recv_ns=at),
                self.writer.write_protobuf(annotations_topic, fox.annotations(rig, msg, i, ts).encode(),
                                           *self.annotations_schema, publish_ns=msg.ts, recv_ns=at),
                self.writer.write_json(step_topic, json.dumps(fox.step_record(rig, msg, i, None, None)).encode(),
                                       STEP_SCHEMA_NAME, publish_ns=msg.ts, recv_ns=at),
            )
            self.mirrored += sum(written)

    def backlog(self) -> int:
        return self._queue.qsize()

    def close(self, timeout: float = 10.0) -> None:
        """Mirrors what is queued, then stops."""
        self._queue.put(None)  # the worker drains the queue before reaching it
        self._thread.join(timeout)


def weights_header(msg: wire.Weights, payload_bytes: int, tensors_recorded: bool) -> bytes:
    """facefind.WeightsHeader JSON of a Weights message (mcaplog.WEIGHTS_HEADER_SCHEMA)."""
    return json.dumps({
        "version": msg.version, "run": msg.run, "arch": msg.arch, "dtype": msg.dtype, "epsilon": msg.epsilon,
        "ts": msg.ts, "sha256": hashlib.sha256(msg.tensors).hexdigest(), "tensor_bytes": len(msg.tensors),
        "payload_bytes": payload_bytes, "tensors_recorded": tensors_recorded,
    }, separators=(",", ":")).encode()


class WeightsSlimmer:
    """Records weights (module doc): every header, full bytes at most once per `every_s` per key. `offer` (the
    Zenoh thread) never waits; past `capacity` queued messages one is dropped and counted."""

    def __init__(self, writer: McapLogWriter, every_s: float | None, capacity: int = 8):
        self.writer = writer
        self.every_ns = None if every_s is None else int(every_s * 1e9)
        self.offered = 0
        self.dropped = 0  # lost: the queue was full (neither header nor tensors recorded; also in writer drops)
        self.full = 0  # recorded with their tensors
        self.headers = 0  # header records written (one per valid weights message)
        self.invalid = 0  # not decodable as Weights: recorded in full, as received
        self.errors = 0
        self._last_full: dict[str, int] = {}  # key -> receive time of the last full message recorded
        self._queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=capacity)
        self._thread = threading.Thread(target=self._run, name="weights-slimmer", daemon=True)
        self._thread.start()

    def offer(self, key: str, payload: bytes, recv_ns: int) -> None:
        self.offered += 1  # only the Zenoh thread counts offers
        try:
            self._queue.put_nowait((key, payload, recv_ns))
        except queue.Full:
            self.dropped += 1
            self.writer.note_drop(key)  # in the recorder's drop count and the file's drops records

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                self._record(*item)
            except Exception:  # a bad message must never end the thread
                self.errors += 1

    def _record(self, key: str, payload: bytes, recv_ns: int) -> None:
        try:
            msg = wire.decode(payload, expect=wire.Weights)
        except wire.WireError:
            self.invalid += 1
            self.writer.write(key, payload, recv_ns)  # every message stays in the recording
            return
        last = self._last_full.get(key)
        keep = self.every_ns is None or last is None or recv_ns - last >= self.every_ns
        if keep:
            keep = self.writer.write(key, payload, recv_ns)  # False: the writer dropped it (counted there)
            if keep:
                self._last_full[key] = recv_ns
                self.full += 1
        header = weights_header(msg, len(payload), keep)
        if self.writer.write_json(keys.weights_header_topic(key), header, WEIGHTS_HEADER_SCHEMA_NAME, publish_ns=msg.ts,
                                  recv_ns=recv_ns):
            self.headers += 1

    def backlog(self) -> int:
        return self._queue.qsize()

    def close(self, timeout: float = 10.0) -> None:
        """Records what is queued, then stops."""
        self._queue.put(None)
        self._thread.join(timeout)


_PREFIX_FILE = re.compile(r"(?P<prefix>(?P<stem>[A-Za-z0-9_.\-]+)-\d{8}-\d{6})-\d{4,}\.mcap")


def resume_prefix(out: Path, stem: str) -> str | None:
    """The newest `<stem>-<YYYYmmdd-HHMMSS>` prefix of a recording already in `out`, if any: a restarted
    recorder goes on with its numbering instead of starting a second sequence."""
    prefixes = sorted(m["prefix"] for p in (out.glob(f"{stem}-*.mcap") if out.is_dir() else [])
                      if (m := _PREFIX_FILE.fullmatch(p.name)) and m["stem"] == stem)
    return prefixes[-1] if prefixes else None


class Recorder:
    """Subscribes, records, mirrors and reports; `run(stop)` publishes stats until `stop` is set."""

    def __init__(self, cfg: RecorderConfig, session: zenoh.Session):
        self.cfg = cfg
        self.session = session
        stem = cfg.rig or "all"
        self.resumed = cfg.prefix is None and resume_prefix(cfg.out, stem) is not None
        prefix = cfg.prefix or resume_prefix(cfg.out, stem) or f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"
        self.path_prefix = cfg.out / prefix
        self.writer = McapLogWriter(self.path_prefix, wire.SCHEMAS, McapLogConfig(
            flush_interval_s=cfg.flush_s,
            rotate_bytes=None if cfg.rotate_mb is None else int(cfg.rotate_mb * MB),
            rotate_s=cfg.rotate_s, queue_max_messages=cfg.queue_messages, queue_max_bytes=int(cfg.queue_mb * MB),
            foxglove_mirrors=cfg.mirrors,
            max_total_bytes=None if cfg.max_total_mb is None else int(cfg.max_total_mb * MB)))
        self.first_index = self.writer.next_index  # the number of this incarnation's first file
        self.mirror = MirrorWorker(self.writer, cfg.mirror_every, cfg.mirror_queue) if cfg.mirrors else None
        self.weights = WeightsSlimmer(self.writer, cfg.weights_every_s)
        self.rates = ByteRates(RateConfig(
            key_rate=None if cfg.key_rate_mb_s is None else cfg.key_rate_mb_s * MB, key_burst=cfg.key_burst_mb * MB,
            total_rate=None if cfg.total_rate_mb_s is None else cfg.total_rate_mb_s * MB,
            total_burst=max(64.0, 8 * (cfg.total_rate_mb_s or 0)) * MB))
        self.progress = ProgressLine("recorder", cfg.progress_every_s)
        self._reported_deletions = 0
        self.own_stats_keys = {bus.stats_key(rig, cfg.component) for rig in cfg.presence_rigs}
        self._lock = threading.Lock()
        self.received = 0  # bus messages, not counting our own stats
        self.ignored = 0  # DELETE samples (nothing to record)
        self.membership_events = 0
        self.callback_s = 0.0  # seconds the Zenoh thread spent in _on_sample, all samples
        self.callback_max_s = 0.0  # the longest single call since the last stats message
        self.live: set[str] = set()  # liveliness keys present now
        self._sub = session.declare_subscriber(cfg.key, zenoh.handlers.Callback(self._on_sample, indirect=False))
        self._alive_sub = session.liveliness().declare_subscriber(
            cfg.key, zenoh.handlers.Callback(self._on_liveliness, indirect=False), history=True)
        self.stats_pubs = [bus.declare_publisher(session, key) for key in sorted(self.own_stats_keys)]
        self.tokens = [bus.declare_alive(session, rig, cfg.component) for rig in cfg.presence_rigs]

    # -- Zenoh threads: copy, hand over, count; never wait --------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        t0 = time.perf_counter()
        recv_ns = time.time_ns()
        if sample.kind != zenoh.SampleKind.PUT:
            with self._lock:
                self.ignored += 1
            return
        key = str(sample.key_expr)
        if is_charged(key) and not self.rates.admit(key, len(sample.payload), time.monotonic()):
            self.writer.note_drop(key)  # over its byte rate: not even copied (counted per key, in the file too)
            return
        payload = sample.payload.to_bytes()
        if keys.is_weights_key(key):
            self.weights.offer(key, payload, recv_ns)  # header always, tensors throttled (its own thread)
        else:
            self.writer.write(key, payload, recv_ns)
        if self.mirror is not None:
            parts = key.split("/", 3)
            if len(parts) >= 3 and parts[2] in MIRRORED_KINDS:
                self.mirror.offer(parts[2], key, payload, recv_ns)
        spent = time.perf_counter() - t0  # how long the Zenoh thread was ours (stats: callback_s, _max_ms)
        with self._lock:
            self.received += key not in self.own_stats_keys
            self.callback_s += spent
            self.callback_max_s = max(self.callback_max_s, spent)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        recv_ns = time.time_ns()
        key = str(sample.key_expr)
        joined = sample.kind == zenoh.SampleKind.PUT
        parts = key.split("/")
        rig = parts[1] if len(parts) > 1 else "unknown"
        with self._lock:
            (self.live.add if joined else self.live.discard)(key)
            self.membership_events += 1
        self.writer.write_event(bus.membership_topic(rig), {
            "event": "join" if joined else "leave", "component": parts[-1], "rig": rig, "key": key,
        }, recv_ns=recv_ns)

    # -- main thread ------------------------------------------------------------------------------------------
    def stats(self, written_per_s: float) -> dict[str, bool | int | float | str]:
        w = self.writer.stats()
        paths = self.writer.paths
        with self._lock:
            values: dict[str, bool | int | float | str] = {
                "received": self.received, "ignored": self.ignored, "membership_events": self.membership_events,
                "live": len(self.live), "callback_s": self.callback_s, "callback_max_ms": self.callback_max_s * 1e3,
            }
            self.callback_max_s = 0.0
        values.update({
            "written": w["written"], "written_per_s": written_per_s, "flushed": w["flushed"],
            "dropped": w["dropped"], "backlog": w["backlog"], "files": w["files"], "errors": w["errors"],
            "unknown": w["unknown"], "writer_cpu_s": w["writer_cpu_s"],
            "file": paths[-1].name[-200:] if paths else "",
            "mb_written": w["bytes"] / MB, "deleted_files": w["deleted_files"], "deleted_mb": w["deleted_bytes"] / MB,
            "rate/dropped": self.rates.refused, "rate/dropped_mb": self.rates.refused_bytes / MB,
            "weights/offered": self.weights.offered, "weights/full": self.weights.full,
            "weights/headers": self.weights.headers, "weights/dropped": self.weights.dropped,
            "weights/invalid": self.weights.invalid, "weights/backlog": self.weights.backlog(),
        })
        if self.mirror is not None:
            values.update({"mirror/offered": self.mirror.offered, "mirror/dropped": self.mirror.dropped,
                           "mirror/written": self.mirror.mirrored, "mirror/backlog": self.mirror.backlog(),
                           "mirror/errors": self.mirror.errors, **self.mirror.counter.snapshot("mirror/wire")})
        return values

    def publish_stats(self, written_per_s: float) -> None:
        payload = wire.Stats(component=self.cfg.component, values=self.stats(written_per_s)).encode()
        for pub in self.stats_pubs:
            pub.put(payload)

    def run(self, stop: threading.Event) -> None:
        last_t, last_written = time.monotonic(), 0
        self._progress_mark = (last_t, 0, 0.0)  # (time, received, bytes) at the last progress line
        while not stop.wait(max(0.0, last_t + self.cfg.stats_s - time.monotonic())):
            now = time.monotonic()
            written = self.writer.stats()["written"]
            self.publish_stats((written - last_written) / max(now - last_t, 1e-9))
            last_t, last_written = now, written
            self.log_deletions()
            if self.progress.due(now):
                self.emit_progress(now)

    def log_deletions(self) -> None:
        deleted = self.writer.deleted
        for path, n in deleted[self._reported_deletions:]:
            print(f"recorder: retention (--max-total-mb {self.cfg.max_total_mb:g}): deleted {path.name} "
                  f"({n / MB:.1f} MB); {len(deleted)} deleted so far", flush=True)
        self._reported_deletions = len(deleted)

    def emit_progress(self, now: float) -> str:
        """The progress line: totals and this interval's rates (messages/s, MB/h)."""
        s = self.stats(0.0)
        t0, received0, mb0 = self._progress_mark
        dt = max(now - t0, 1e-9)
        self._progress_mark = (now, int(s["received"]), float(s["mb_written"]))
        return self.progress.emit(
            messages=s["received"], messages_per_s=(int(s["received"]) - received0) / dt,
            MB=float(s["mb_written"]), MB_per_h=(float(s["mb_written"]) - mb0) / dt * 3600,
            drops=s["dropped"], files=s["files"], deleted=s["deleted_files"],
            weights=f"{self.weights.full} full/{self.weights.headers}")

    def close(self) -> None:
        """Stop listening, mirror what is queued, finish the file."""
        self._sub.undeclare()
        self._alive_sub.undeclare()
        if self.mirror is not None:
            self.mirror.close()
        self.weights.close()
        self.writer.close()
        for pub in self.stats_pubs:
            pub.undeclare()
        for token in self.tokens:
            token.undeclare()


def _positive_or_none(value: str) -> float | None:
    x = float(value)
    if x < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return None if x == 0 else x


def _weights_every(value: str) -> float | None:
    if value.strip().lower() == "all":
        return None
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be 'all' or a number of seconds >= 0, got {value!r}") from None
    if not x >= 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"must be 'all' or a number of seconds >= 0, got {value!r}")
    return None if x == 0 else x


def parse_args(argv: list[str] | None = None) -> RecorderConfig:
    d = RecorderConfig()
    from facefind_common.utils import cliargs

    p = cliargs.ArgumentParser(prog="python -m services.recorder", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=d.out, help="folder for the .mcap files")
    p.add_argument("--rig", choices=wire.RIGS, default=None, help="record facefind/<rig>/** only (default: all)")
    p.add_argument("--id", dest="component", default=d.component, help="component id (stats and liveliness)")
    p.add_argument("--connect", action="append", type=cliargs.endpoint, default=None,
                   help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--listen", action="append", type=cliargs.endpoint, default=None,
                   help="Zenoh endpoint to listen on (peer mode)")
    p.add_argument("--mode", choices=["client", "peer"], default=d.mode)
    p.add_argument("--prefix", default=None, help="file name prefix (default <rig or all>-<start time>)")
    p.add_argument("--no-mirrors", action="store_true", help="no Foxglove image/annotations/step/plot mirrors")
    p.add_argument("--mirror-every", type=int, default=d.mirror_every, help="mirror every Nth segment per key")
    p.add_argument("--flush-s", type=float, default=d.flush_s, help="flush interval (what a SIGKILL may lose)")
    p.add_argument("--rotate-mb", type=_positive_or_none, default=argparse.SUPPRESS,
                   help=f"new file past this (0: never; default {d.rotate_mb:g}, or a quarter of --max-total-mb)")
    p.add_argument("--rotate-s", type=_positive_or_none, default=d.rotate_s, help="new file after this (0: never)")
    p.add_argument("--queue-messages", type=int, default=d.queue_messages, help="writer backlog bound (messages)")
    p.add_argument("--queue-mb", type=float, default=d.queue_mb, help="writer backlog bound (MB)")
    p.add_argument("--stats-s", type=float, default=d.stats_s, help="stats interval")
    p.add_argument("--weights-every", type=_weights_every, default=d.weights_every_s, metavar="SECONDS|all",
                   help=f"record a weights message's tensors at most this often (default {d.weights_every_s:g}; "
                        "'all' or 0: every one); every message's header is recorded either way")
    p.add_argument("--max-total-mb", type=_positive_or_none, default=d.max_total_mb,
                   help="retention: delete the oldest finished files past this total (never the open one; "
                        f"default {d.max_total_mb:g}; 0: keep everything)")
    p.add_argument("--key-rate-mb-s", type=_positive_or_none, default=d.key_rate_mb_s,
                   help=f"bytes a key may add per second, MB (default {d.key_rate_mb_s:g}; 0: no bound); past it "
                        "messages are dropped and counted")
    p.add_argument("--key-burst-mb", type=cliargs.number_in(0.001, 1024.0, what="a size in MB"),
                   default=d.key_burst_mb, help=f"a key's burst, MB: a larger message is always dropped (default "
                                                f"{d.key_burst_mb:g})")
    p.add_argument("--total-rate-mb-s", type=_positive_or_none, default=d.total_rate_mb_s,
                   help=f"the same over all keys (default {d.total_rate_mb_s:g}; 0: no bound); control, eval, "
                        "membership and weights are never charged")
    add_progress_flag(p)
    a = p.parse_args(argv)
    if a.flush_s <= 0 or a.stats_s <= 0:
        p.error("--flush-s and --stats-s must be > 0")
    if a.mirror_every < 1 or a.queue_messages < 1 or a.queue_mb <= 0:
        p.error("--mirror-every and --queue-messages must be >= 1, --queue-mb > 0")
    try:
        bus.stats_key("arm", a.component)
    except ValueError as e:
        p.error(str(e))
    if a.mode == "client" and a.listen:
        p.error("--listen needs --mode peer")
    if hasattr(a, "rotate_mb"):
        rotate_mb = a.rotate_mb
    else:
        rotate_mb = d.rotate_mb if a.max_total_mb is None else min(d.rotate_mb, a.max_total_mb / 4)
    if a.max_total_mb is not None and (rotate_mb is None or rotate_mb > a.max_total_mb / 2):
        p.error("--max-total-mb needs files of at most half of it (--rotate-mb): retention deletes finished "
                "files only")
    connect = tuple(a.connect) if a.connect else (() if a.mode == "peer" and a.listen else d.connect)
    return RecorderConfig(
        out=a.out, rig=a.rig, component=a.component, connect=connect, listen=tuple(a.listen or ()), mode=a.mode,
        prefix=a.prefix, mirrors=not a.no_mirrors, mirror_every=a.mirror_every, flush_s=a.flush_s,
        rotate_mb=rotate_mb, rotate_s=a.rotate_s, queue_messages=a.queue_messages, queue_mb=a.queue_mb,
        stats_s=a.stats_s, weights_every_s=a.weights_every, max_total_mb=a.max_total_mb,
        key_rate_mb_s=a.key_rate_mb_s, key_burst_mb=a.key_burst_mb, total_rate_mb_s=a.total_rate_mb_s,
        progress_every_s=a.progress_every)


def main(argv: list[str] | None = None) -> int:
    cfg = parse_args(argv)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        session = bus.open_session(cfg.mode, connect=cfg.connect, listen=cfg.listen, role="recorder")
    except zenoh.ZError as e:
        print(f"recorder: cannot open a Zenoh session ({cfg.mode}, {list(cfg.connect)}): {e}", file=sys.stderr)
        return 1
    with session:
        recorder = Recorder(cfg, session)
        every = "all" if cfg.weights_every_s is None else f"every {cfg.weights_every_s:g} s"
        resumed = f" (resumed: numbering goes on at {recorder.first_index:04d})" if recorder.resumed else ""
        retention = f"{cfg.max_total_mb:g} MB" if cfg.max_total_mb else "off"
        files = f"{cfg.rotate_mb:g} MB" if cfg.rotate_mb else "unbounded"
        print(f"recorder: {cfg.key} -> {recorder.path_prefix}-NNNN.mcap{resumed}; mirrors "
              f"{'on' if cfg.mirrors else 'off'}, weights tensors {every}, files {files}, retention {retention}",
              flush=True)
        try:
            recorder.run(stop)
        finally:
            recorder.close()
        recorder.log_deletions()
        s = recorder.stats(0.0)
        print(f"recorder: stopped; {s['written']} messages written ({s['mb_written']:.1f} MB), {s['dropped']} "
              f"dropped, weights {recorder.weights.full} full of {recorder.weights.headers}, "
              f"files: {', '.join(str(p) for p in recorder.writer.paths) or 'none'}", flush=True)
    return 0
