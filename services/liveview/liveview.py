"""The live view: the running system in Foxglove or Lichtblick over a WebSocket (the official foxglove-sdk).

    bus (client, role operator) --Inbox (bounded, drop+count)--> main loop --foxglove channels--> ws://host:8765
        transitions/<src>  -> FramePacer (newest segment per source, at most max_fps frames/s) -> image,
                              annotations, step
        stats/<c>, episodes/<a>, eval -> <key>/plot (flat JSON, the recorder's mirror topics and schema)
        liveliness                    -> membership (join/leave events) and membership/live (who is alive)
        weights (RingChannel(1))      -> a Q-network, reloaded at most every weights_every_s, for step.q_values

Topics, per source <src> (an actor's or the bridge's id):
- `facefind/<rig>/transitions/<src>/image`: foxglove.CompressedImage, the 84x84 state as JPEG (protobuf).
- `facefind/<rig>/transitions/<src>/annotations`: foxglove.ImageAnnotations: the face box, the image centre
  (cross), the tau circle (radius tau * (H + W) = 10.5 px of the 84x84 state) and the chosen action as text;
  box and circle are green when the face centre lies inside the circle (box red, circle yellow otherwise).
- `facefind/<rig>/transitions/<src>/step`: JSON: episode, step, action (1-8, Table 1), reward, terminated,
  truncated, weights_version acted with, the 8 Q-values of the view's own network and its version, the
  centring ratio; poses, and for the bridge (real=True) pan/tilt in radians and EVI-D70 VISCA units and the
  soft limits.
The frame's messages come from facefind_common/recording/foxglove_mirror.py, which the recorder uses too: it writes
the same image, annotations and step topics with the same protobuf schemas (and `<key>/plot` with the same
JSON), so one layout (docs/foxglove-layout.json) opens a recording too; `facefind replay FILE` feeds this view.

Never slowing learning: the Zenoh callbacks only copy into bounded queues (full: the sample is dropped and
counted); frames are paced per source (a newer segment replaces one not yet shown: dropped, never queued);
nothing is encoded for a channel that no client subscribes to; and the SDK keeps at most `backlog` messages
per client, dropping the oldest for a slow one. Its own figures go to its log (its `viewer` role publishes
nothing on the bus).

Not trusting senders or browsers (docs/security.md): a source is named by its key (which the router's access
control ties to the sender), not by the payload's actor field; a source silent for `idle_s` is forgotten, state
and channels, and at most `max_sources` are shown; the front admits only pages of allowed origins and, with a
token, only requests carrying it (access.py).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import threading
import time
from dataclasses import dataclass, field

import foxglove
import numpy as np
import zenoh
from foxglove.channels import CameraCalibrationChannel, CompressedImageChannel, ImageAnnotationsChannel
from foxglove.messages import CameraCalibration

from facefind_common.recording.foxglove_mirror import (  # the frame's messages, shared with the recorder's mirrors
    JPEG_QUALITY,
    SIDE,
    STEP_SCHEMA,
    STEP_SCHEMA_NAME,
    annotations,
    annotations_topic,
    centring_ratio,  # noqa: F401 - re-exported (tests/test_liveview.py)
    compressed_image,
    frame_id,
    image_topic,
    plot_topic,
    plot_values,
    step_record,
    step_topic,
    timestamp,
)
from facefind_common.recording.mcaplog import (
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    STATS_SCHEMA,
    STATS_SCHEMA_NAME,
    stats_json,
)
from facefind_common.transport import bus, wire
from facefind_common.utils.progress import DEFAULT_EVERY_S, ProgressLine
from services.liveview.access import DEFAULT_ORIGINS, AccessPolicy, forbidden, normalise_origin, read_token
from services.liveview.compat import CompatFront


@dataclass(frozen=True)
class LiveViewConfig:
    rig: str = "ptz"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    host: str = "127.0.0.1"  # 0.0.0.0 in a container, where Compose publishes the port on 127.0.0.1 only
    port: int = 8765
    max_fps: float = 10.0  # frames per second per source, at most
    weights_every_s: float = 2.0  # reload the Q-network from the newest weights at most this often
    q_values: bool = True  # run the network on the frames shown (only while a client subscribes to step)
    backlog: int = 64  # messages the SDK buffers per client; past that it drops the oldest
    jpeg_quality: int = JPEG_QUALITY  # the recorder's mirror quality
    inbox: int = 16  # transitions segments waiting for the main loop; past that dropped (counted)
    progress_every_s: float = DEFAULT_EVERY_S
    server_name: str = "facefind live view"
    # Who may connect (access.py): web pages of these origins (default: served from this machine) and, with a
    # token, only requests that carry it.
    allow_origins: tuple[str, ...] = DEFAULT_ORIGINS
    token: str | None = None
    idle_s: float = 60.0  # a source (and a plot topic) silent this long is forgotten: its state and channels
    max_sources: int = 64  # sources shown at once; segments of more are dropped (counted)


# ---------------------------------------------------------------------------------------------------------
# Topics: the recorder's mirror names (<key>/image, <key>/plot, <rig>/membership) plus the view's own


def viewer_schema(schema: dict) -> dict:
    """A JSON schema as Foxglove Studio 1.x reads one: it drops a channel whose schema has no top-level
    `properties` ("Cannot convert undefined or null to object"), so a free-form one gets an empty list; the
    messages are shown and plotted whole either way."""
    return schema if "properties" in schema else {**schema, "properties": {}}


def calibration_topic(rig: str, source: str) -> str:
    return f"{bus.transitions_key(rig, source)}/calibration"


def calibration(msg: wire.Transitions, i: int, ts) -> CameraCalibration:
    """A pinhole model of frame i's SIDE x SIDE state in the image's own frame_id, which Image and 3D panels
    need to place the picture (Foxglove's newer Image panel, Lichtblick). The focal length is nominal (f = SIDE,
    about 53 degrees across): the bus carries no camera intrinsics."""
    f, c = float(SIDE), SIDE / 2
    return CameraCalibration(timestamp=ts, frame_id=frame_id(msg, i), width=SIDE, height=SIDE,
                             distortion_model="plumb_bob", D=[0.0] * 5, K=[f, 0, c, 0, f, c, 0, 0, 1],
                             R=[1, 0, 0, 0, 1, 0, 0, 0, 1], P=[f, 0, c, 0, 0, f, c, 0, 0, 0, 1, 0])


def live_topic(rig: str) -> str:
    return f"{bus.membership_topic(rig)}/live"


LIVE_SCHEMA_NAME = "facefind.Membership"
LIVE_SCHEMA = {"title": LIVE_SCHEMA_NAME, "type": "object",
               "properties": {"live": {"type": "array", "items": {"type": "string"}}, "count": {"type": "integer"}}}


# ---------------------------------------------------------------------------------------------------------
# Pacing: the newest segment per source, played out at most max_fps frames per second


@dataclass
class _Playing:
    msg: wire.Transitions
    next_frame: int = 0
    last_emit: float = -math.inf

    @property
    def end(self) -> int:
        """Frames to show: a segment's last frame is the next segment's first, unless the episode ends there."""
        ended = bool(self.msg.terminated[-1] or self.msg.truncated[-1])
        return len(self.msg.frames) if ended else len(self.msg.frames) - 1


@dataclass
class FramePacer:
    """Per source, the newest Transitions segment and the next of its frames to show. `offer` replaces a
    segment whose frames are not all shown yet (they count as `dropped_frames`): a viewer sees the present,
    never a growing queue. `due(now)` returns (source, segment, frame index) for each source whose next frame
    is due, at most one per source per 1/max_fps seconds."""

    max_fps: float
    playing: dict[str, _Playing] = field(default_factory=dict)
    shown_frames: int = 0
    dropped_frames: int = 0

    def offer(self, msg: wire.Transitions, source: str | None = None) -> None:
        """`source`: the key's last chunk, which the router checked (the view passes it; default msg.actor)."""
        source = msg.actor if source is None else source
        old = self.playing.get(source)
        if old is not None:
            self.dropped_frames += max(0, old.end - old.next_frame)
        self.playing[source] = _Playing(msg, 0, -math.inf if old is None else old.last_emit)

    def due(self, now: float) -> list[tuple[str, wire.Transitions, int]]:
        out = []
        gap = 1.0 / self.max_fps
        for source, p in self.playing.items():
            if p.next_frame < p.end and now - p.last_emit >= gap:
                out.append((source, p.msg, p.next_frame))
                p.next_frame += 1
                p.last_emit = now
                self.shown_frames += 1
        return out


# ---------------------------------------------------------------------------------------------------------
# The service


class QView:
    """The learner's newest weights, loaded into a Q-network at most every `every_s` (the actor's Policy: it
    follows a plain or a dueling head). One thread of torch, so the view never competes with the learner for
    more than one core."""

    def __init__(self, every_s: float):
        import torch

        from facefind_common.runtime.actor import Policy

        torch.set_num_threads(1)
        self.every_s = every_s
        self.policy = Policy()
        self.pending: wire.Weights | None = None
        self._last_load = -math.inf
        self.loads = 0

    @property
    def version(self) -> int | None:
        return None if self.policy.version == wire.NO_WEIGHTS else self.policy.version

    def offer(self, weights: wire.Weights | None) -> None:
        """Keeps `weights` for the next load if newer than what is pending, or else than what is loaded."""
        if weights is None:
            return
        if self.pending is not None:
            if bus.is_newer(weights, self.pending):
                self.pending = weights
        elif (self.policy.version == wire.NO_WEIGHTS or weights.run != self.policy.run
              or weights.version > self.policy.version):
            self.pending = weights

    def maybe_load(self, now: float) -> None:
        if self.pending is None or now - self._last_load < self.every_s:
            return
        weights, self.pending = self.pending, None
        self._last_load = now
        self.loads += self.policy.load(weights)

    def q(self, frame: np.ndarray) -> np.ndarray | None:
        if self.version is None:
            return None
        return self.policy.q_values(frame[None])[0]


class LiveView:
    """Subscribes, paces and serves; `run(stop)` until `stop` is set. Its channels live in a foxglove.Context
    of its own, not the SDK's global one (several views can share a process)."""

    def __init__(self, cfg: LiveViewConfig, session: zenoh.Session):
        self.cfg = cfg
        self.session = session
        self.context = foxglove.Context()
        self.counter = wire.DecodeCounter()
        rig = cfg.rig
        self.transitions = bus.Inbox(session, bus.transitions_key(rig), capacity=cfg.inbox,
                                     expect=wire.Transitions, counter=self.counter)
        self.scalars = [bus.Inbox(session, key, capacity=256, counter=self.counter)
                        for key in (bus.stats_key(rig), bus.episodes_key(rig), bus.eval_key(rig))]
        self._events: list[bus.MemberEvent] = []
        self._events_lock = threading.Lock()
        self.membership = bus.Membership(session, rig, on_change=self._on_member)
        self.qview = QView(cfg.weights_every_s) if cfg.q_values else None
        self._weights_sub = session.declare_subscriber(bus.weights_key(rig), zenoh.handlers.RingChannel(1)) \
            if cfg.q_values else None
        self.pacer = FramePacer(cfg.max_fps)
        self._last_live = -math.inf
        self.channels: dict[str, object] = {}
        self._used: dict[str, float] = {}  # topic -> when its channel was last used (idle ones are closed)
        self._seen: dict[str, float] = {}  # source (key) -> when its last segment arrived
        self._clock = time.monotonic()  # poll()'s time: channel use and eviction go by it
        self._last_evict = -math.inf
        self.evicted = 0  # sources and plot topics forgotten after idle_s
        self.too_many_sources = 0  # segments of a source past max_sources, dropped
        self.policy = AccessPolicy(cfg.allow_origins, cfg.token)
        self.logged = 0  # messages handed to the SDK
        self.skipped = 0  # frames not encoded: no client subscribed
        self.progress = ProgressLine("liveview", cfg.progress_every_s)
        self.server = self._start_server()
        self._live_channel()  # advertised from the start: a client sees the view is up
        if cfg.q_values:
            threading.Thread(target=self._fetch_weights, name="liveview-weights", daemon=True).start()

    def _start_server(self) -> foxglove.WebSocketServer:
        """The SDK's WebSocket server on a free loopback port, behind the compatibility front (compat.py: it
        also takes clients that offer only `foxglove.websocket.v1`) on cfg.host:cfg.port, or on a free port when
        that one is taken (a second `facefind up` on a shared machine): said in the log, never a crash loop of a
        service nobody needs for learning."""
        cfg = self.cfg
        server = foxglove.start_server(name=cfg.server_name, host="127.0.0.1", port=0, context=self.context,
                                       message_backlog_size=cfg.backlog)
        try:
            self.front = CompatFront(server.port, cfg.host, cfg.port, admit=self._admit).start()
        except OSError as e:
            if cfg.port == 0 or e.errno != errno.EADDRINUSE:
                server.stop()
                raise
            self.front = CompatFront(server.port, cfg.host, 0, admit=self._admit).start()
            print(f"liveview: port {cfg.port} is taken ({e}); serving on port {self.front.port} instead", flush=True)
        return server

    @property
    def port(self) -> int:
        return self.front.port

    def _admit(self, head: bytes) -> bytes | None:
        """The front's check of each upgrade request (access.py): None, or the 403 that refuses it (logged)."""
        reason = self.policy.refusal(head)
        if reason is None:
            return None
        refused = self.front.forbidden + 1 if getattr(self, "front", None) else 1
        if refused & (refused - 1) == 0:  # 1st, 2nd, 4th, ...: a page retrying in a loop must not flood the log
            print(f"liveview: refused a connection: {reason} ({refused} refused so far)", flush=True)
        return forbidden(reason)

    # -- Zenoh threads --------------------------------------------------------------------------------------
    def _on_member(self, event: bus.MemberEvent) -> None:
        with self._events_lock:
            self._events.append(event)

    def _fetch_weights(self) -> None:
        with contextlib.suppress(zenoh.ZError):  # no learner yet: the subscription brings the next weights
            self.qview.offer(bus.fetch_latest_weights(self.session, self.cfg.rig, timeout=5.0, counter=self.counter))

    # -- channels ----------------------------------------------------------------------------------------------
    def _channel(self, topic: str, make) -> object:
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = make(topic)
        self._used[topic] = self._clock
        return ch

    def _evict(self, now: float) -> None:
        """Forgets sources silent for idle_s (their segment and channels) and closes channels unused as long
        (plots of components gone): an actor id used once costs nothing after a minute."""
        idle = self.cfg.idle_s
        for source in [s for s, t in self._seen.items() if now - t >= idle]:
            del self._seen[source]
            self.pacer.playing.pop(source, None)
            self.evicted += 1
        keep = {live_topic(self.cfg.rig), bus.membership_topic(self.cfg.rig)}
        for topic in [t for t, used in self._used.items() if now - used >= idle and t not in keep]:
            del self._used[topic]
            channel = self.channels.pop(topic, None)
            if channel is not None:
                channel.close()

    def _json_channel(self, topic: str, name: str, schema: dict) -> foxglove.Channel:
        data = json.dumps(viewer_schema(schema), sort_keys=True, separators=(",", ":")).encode()
        return self._channel(topic, lambda t: foxglove.Channel(
            t, schema=foxglove.Schema(name=name, encoding="jsonschema", data=data), message_encoding="json",
            context=self.context))

    def _live_channel(self) -> foxglove.Channel:
        return self._json_channel(live_topic(self.cfg.rig), LIVE_SCHEMA_NAME, LIVE_SCHEMA)

    # -- main thread -------------------------------------------------------------------------------------------
    def poll(self, now: float | None = None) -> None:
        """One round: weights, scalars, membership, new segments, due frames."""
        now = time.monotonic() if now is None else now
        self._clock = now
        if self._weights_sub is not None:
            sample = self._weights_sub.try_recv()
            if sample is not None:
                self.qview.offer(self.counter.decode(sample.payload.to_bytes(), expect=wire.Weights))
        for inbox in self.scalars:
            while (item := inbox.get_raw(0)) is not None:
                self._scalars(*item)
        self._membership(now)
        while (item := self.transitions.get_raw(0)) is not None:
            key, payload = item
            source = key.rsplit("/", 1)[-1]  # the key the router checked, not the payload's actor field
            if source not in self._seen and len(self._seen) >= self.cfg.max_sources:
                self.too_many_sources += 1
                continue
            msg = self.counter.decode(payload, expect=wire.Transitions)
            if msg is not None:
                self._seen[source] = now
                self.pacer.offer(msg, source)
        if now - self._last_evict >= 1.0:
            self._last_evict = now
            self._evict(now)
        for source, msg, i in self.pacer.due(now):
            self._frame(source, msg, i)

    def _scalars(self, key: str, payload: bytes) -> None:
        channel = self._json_channel(plot_topic(key), STATS_SCHEMA_NAME, STATS_SCHEMA)
        if not channel.has_sinks():
            return
        msg = self.counter.decode(payload)
        values = None if msg is None else plot_values(msg)
        if values is not None:
            channel.log(stats_json(values), log_time=time.time_ns())
            self.logged += 1

    def _membership(self, now: float) -> None:
        """Join/leave events as the recorder writes them; who is alive at each change and every second (a
        client that connects later sees it at once)."""
        with self._events_lock:
            events, self._events = self._events, []
        rig = self.cfg.rig
        channel = self._json_channel(bus.membership_topic(rig), EVENT_SCHEMA_NAME, EVENT_SCHEMA)
        for e in events:
            channel.log(json.dumps({"event": "join" if e.joined else "leave", "component": e.component,
                                    "rig": rig, "key": bus.alive_key(rig, e.component)}).encode(),
                        log_time=int(e.time * 1e9))
            self.logged += 1
        if events or now - self._last_live >= 1.0:
            self._last_live = now
            live = sorted(self.membership.live)
            self._live_channel().log(json.dumps({"live": live, "count": len(live)}).encode(),
                                     log_time=time.time_ns())
            self.logged += 1

    def _frame(self, source: str, msg: wire.Transitions, i: int) -> None:
        rig = self.cfg.rig
        image = self._channel(image_topic(rig, source), lambda t: CompressedImageChannel(t, context=self.context))
        notes = self._channel(annotations_topic(rig, source),
                              lambda t: ImageAnnotationsChannel(t, context=self.context))
        step = self._json_channel(step_topic(rig, source), STEP_SCHEMA_NAME, STEP_SCHEMA)
        calib = self._channel(calibration_topic(rig, source),
                              lambda t: CameraCalibrationChannel(t, context=self.context))
        if not (image.has_sinks() or notes.has_sinks() or step.has_sinks() or calib.has_sinks()):
            self.skipped += 1
            return
        now_ns = time.time_ns()
        ts = timestamp(now_ns)
        frame = np.asarray(msg.frames[i])
        if image.has_sinks():
            image.log(compressed_image(msg, i, ts, self.cfg.jpeg_quality), log_time=now_ns)
            self.logged += 1
        if notes.has_sinks():
            notes.log(annotations(rig, msg, i, ts), log_time=now_ns)
            self.logged += 1
        if calib.has_sinks():  # with every frame: a viewer that connects later has it with its first picture
            calib.log(calibration(msg, i, ts), log_time=now_ns)
            self.logged += 1
        if step.has_sinks():
            q, version = None, None
            if self.qview is not None:
                self.qview.maybe_load(time.monotonic())
                q, version = self.qview.q(frame), self.qview.version
            step.log(json.dumps(step_record(rig, msg, i, q, version)).encode(), log_time=now_ns)
            self.logged += 1

    def figures(self) -> dict:
        return {"channels": len(self.channels), "shown": self.pacer.shown_frames,
                "dropped_frames": self.pacer.dropped_frames, "logged": self.logged, "skipped": self.skipped,
                "q_version": self.qview.version if self.qview else "-", "evicted": self.evicted,
                "too_many_sources": self.too_many_sources, "forbidden": self.front.forbidden,
                **self.counter.snapshot()}

    def run(self, stop: threading.Event, tick_s: float = 0.02) -> None:
        while not stop.wait(tick_s):
            self.poll()
            if self.progress.due():
                f = self.figures()
                self.progress.emit(frames=f["shown"], dropped=f["dropped_frames"], logged=f["logged"],
                                   q_version=f["q_version"], accepted=f["wire/accepted"])

    def close(self) -> None:
        self.front.stop()
        self.server.stop()
        self.transitions.close()
        for inbox in self.scalars:
            inbox.close()
        self.membership.close()
        if self._weights_sub is not None:
            self._weights_sub.undeclare()


def parse_args(argv: list[str] | None = None) -> LiveViewConfig:
    from facefind_common.utils import cliargs
    from facefind_common.utils.progress import add_progress_flag

    d = LiveViewConfig()
    p = cliargs.ArgumentParser(prog="python -m services.liveview", description=__doc__.splitlines()[0])
    p.add_argument("--rig", choices=wire.RIGS, default=d.rig)
    p.add_argument("--connect", action="append", type=cliargs.endpoint, default=None,
                   help="Zenoh router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--host", default=d.host, help=f"WebSocket address to listen on (default {d.host})")
    p.add_argument("--port", type=cliargs.int_at_least(0, 65535), default=d.port,
                   help=f"WebSocket port (default {d.port}; 0: any free one)")
    p.add_argument("--max-fps", type=cliargs.number_in(0.0, 60.0, open_low=True), default=d.max_fps,
                   help=f"frames per second per camera, at most (default {d.max_fps:g})")
    p.add_argument("--no-q-values", action="store_true", help="do not run the network on the frames shown")
    p.add_argument("--allow-origin", action="append", type=cliargs.arg_type(normalise_origin), default=[],
                   metavar="ORIGIN", help="also admit web pages of ORIGIN (repeatable; e.g. https://app.foxglove.dev; "
                                          "'*': any; default: pages served from this machine only)")
    p.add_argument("--token-file", type=cliargs.arg_type(read_token), default=None, metavar="FILE",
                   help="require the token on the file's first line (ws://HOST:PORT/?token=...)")
    p.add_argument("--idle-s", type=cliargs.number_in(1.0, 86400.0), default=d.idle_s,
                   help=f"forget a source silent this long, seconds (default {d.idle_s:g})")
    add_progress_flag(p)
    a = p.parse_args(argv)
    return LiveViewConfig(rig=a.rig, connect=tuple(a.connect or d.connect), host=a.host, port=a.port,
                          max_fps=a.max_fps, q_values=not a.no_q_values, progress_every_s=a.progress_every,
                          allow_origins=(*d.allow_origins, *a.allow_origin), token=a.token_file, idle_s=a.idle_s)


def main(argv: list[str] | None = None) -> int:
    import signal
    import sys

    cfg = parse_args(argv)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        session = bus.open_session("client", connect=cfg.connect, role="viewer")  # read-only (auth.PERMISSIONS)
    except zenoh.ZError as e:
        print(f"liveview: cannot open a Zenoh session ({list(cfg.connect)}): {e}", file=sys.stderr)
        return 1
    with session:
        view = LiveView(cfg, session)
        print(f"liveview: rig {cfg.rig} from {list(cfg.connect)} on ws://{cfg.host}:{view.port} "
              f"(Foxglove or Lichtblick: Open connection)", flush=True)
        try:
            view.run(stop)
        finally:
            view.close()
    return 0
