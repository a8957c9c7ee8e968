"""The recorder service, as separate processes on loopback: a router, the recorder, publisher processes.

Every wait is on a condition (the recorder's own stats, a process's output) with a deadline.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import cv2
import jsonschema
import msgpack
import numpy as np
import pytest
from foxglove.messages import CompressedImage, Timestamp
from mcap.reader import make_reader

from facefind_common.ops import replaytool
from facefind_common.recording import foxglove_mirror as liveview  # the live view's topics and messages
from facefind_common.recording import mcaplog
from facefind_common.transport import bus, wire

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
pytestmark = pytest.mark.timeout(90)




def start_recorder(endpoint: str, out: Path, *extra: str) -> subprocess.Popen:
    log = open(out.parent / f"{out.name}.log", "wb")  # noqa: SIM115 - closed with the process
    return subprocess.Popen([sys.executable, "-m", "services.recorder", "--connect", endpoint, "--out", str(out),
                             "--flush-s", "0.2", "--stats-s", "0.2", *extra],
                            stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=ENV)


class RecorderStats:
    """The recorder's Stats as the test sees them on the bus."""

    def __init__(self, session, rig: str):
        self.inbox = bus.Inbox(session, bus.stats_key(rig, "recorder"), capacity=64, expect=wire.Stats)
        self.latest: dict = {}

    def wait_for(self, predicate: Callable[[dict], bool], timeout: float, what: str) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            msg = self.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            if msg is not None:
                self.latest = msg.values
                if predicate(msg.values):
                    return msg.values
            assert time.monotonic() < deadline, f"recorder stats never showed {what}; last: {self.latest}"


def segment(rng: np.random.Generator, rig: str, actor: str, episode: int, t: int) -> wire.Transitions:
    return wire.Transitions(
        rig=rig, actor=actor, episode=episode, frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, 8, t, dtype=np.uint8), rewards=np.full(t, -0.05, np.float32),
        terminated=np.zeros(t, bool), truncated=np.zeros(t, bool), weights_version=np.zeros(t, np.int64))


# A publisher process: known Transitions, Stats and EpisodeStats; what it sent (in order) goes to a file.
PUBLISHER = textwrap.dedent("""
    import sys, msgpack, numpy as np
    from facefind_common.transport import bus, wire
    endpoint, rig, actor, n, dump = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
    rng = np.random.default_rng(len(actor) * 1000 + ord(actor[-1]))
    with bus.open_session("client", connect=[endpoint]) as s:
        token = bus.declare_alive(s, rig, actor)
        pubs = {k: bus.declare_publisher(s, k) for k in
                (bus.transitions_key(rig, actor), bus.stats_key(rig, actor), bus.episodes_key(rig, actor))}
        assert all(bus.wait_for_subscribers(p, 20) for p in pubs.values()), "no recorder"
        sent = []
        for i in range(n):
            t = 1 + i % 20
            msgs = [(bus.transitions_key(rig, actor), wire.Transitions(
                        rig=rig, actor=actor, episode=i, frames=rng.integers(0, 256, (t + 1, 84, 84), np.uint8),
                        actions=rng.integers(0, 8, t, np.uint8), rewards=np.full(t, -0.05, np.float32),
                        terminated=np.arange(t) == t - 1, truncated=np.zeros(t, bool),
                        weights_version=np.zeros(t, np.int64))),
                    (bus.episodes_key(rig, actor), wire.EpisodeStats(
                        rig=rig, actor=actor, episode=i, steps=t, episode_return=-0.05 * t, success=i % 3 == 0,
                        epsilon=0.4, weights_version=-1))]
            if i % 2 == 0:
                msgs.append((bus.stats_key(rig, actor), wire.Stats(
                    component=actor, values={"i": i, "loss": float("nan") if i == 0 else 0.5 / (i + 1),
                                             "ok": True, "note": "text is not plotted"})))
            for key, msg in msgs:
                payload = msg.encode()
                pubs[key].put(payload)
                sent.append((key, payload))
        with open(dump, "wb") as f:
            f.write(msgpack.packb(sent, use_bin_type=True))
        print(len(sent), flush=True)
        sys.stdin.readline()  # stay on the bus until the test has seen everything arrive
""")


# foxglove.CompressedImage's and ImageAnnotations' protobuf field numbers (foxglove-sdk's FileDescriptorSet)
IMAGE_DATA, IMAGE_FORMAT, IMAGE_FRAME_ID = 2, 3, 4
NOTES_CIRCLES, NOTES_POINTS, NOTES_TEXTS = 1, 2, 3


def pb_fields(data: bytes) -> dict[int, list]:
    """A protobuf message's top-level fields (number -> values; length-delimited ones as bytes), read from the
    wire format itself: no protobuf library here, and the check does not trust the SDK that wrote it."""
    def varint(at: int) -> tuple[int, int]:
        value = shift = 0
        while True:
            b = data[at]
            value, shift, at = value | (b & 0x7F) << shift, shift + 7, at + 1
            if b < 0x80:
                return value, at

    out: dict[int, list] = defaultdict(list)
    at = 0
    while at < len(data):
        tag, at = varint(at)
        number, kind = tag >> 3, tag & 7
        if kind == 0:
            value, at = varint(at)
        elif kind == 2:
            n, at = varint(at)
            value, at = data[at:at + n], at + n
        elif kind in (1, 5):
            n = 8 if kind == 1 else 4
            value, at = data[at:at + n], at + n
        else:
            raise ValueError(f"wire type {kind} at {at}")
        out[number].append(value)
    assert at == len(data)
    return dict(out)


def recorded(out: Path) -> list[mcaplog.LoggedMessage]:
    return [m for p in sorted(out.glob("*.mcap")) for m in mcaplog.iter_messages(p)]


def test_every_published_message_is_recorded_byte_for_byte(router, tmp_path):
    out = tmp_path / "rec"
    recorder = start_recorder(router, out)  # all rigs
    publishers = []
    try:
        with bus.open_session("client", connect=[router]) as session:
            arm, ptz = RecorderStats(session, "arm"), RecorderStats(session, "ptz")
            arm.wait_for(lambda v: True, 30, "anything (recorder up)")
            for rig, actor in (("arm", "pub-0"), ("ptz", "pub-1")):
                publishers.append(subprocess.Popen(
                    [sys.executable, "-c", PUBLISHER, router, rig, actor, "12", str(tmp_path / f"{actor}.msgpack")],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=REPO, env=ENV))
            total = sum(int(p.stdout.readline() or 0) for p in publishers)
            assert total == 2 * (12 * 2 + 6)
            arm.wait_for(lambda v: v["received"] >= total and v["backlog"] == 0 and v["mirror/backlog"] == 0, 20,
                         f"{total} received and written")
            for p in publishers:  # their tokens go: the recorder records the leaves
                p.stdin.close()
                assert p.wait(20) == 0
            # 2 joins of its own tokens (arm, ptz), 2 publisher joins, 2 leaves; only its own two left
            last = ptz.wait_for(lambda v: v["membership_events"] >= 6 and v["live"] == 2, 20, "the leaves")
        assert last["received"] == total and last["dropped"] == 0
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(30) == 0
    finally:
        for p in [*publishers, recorder]:
            p.kill()
            p.wait(10)

    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1 and mcaplog.summarize(files[0])["finished"]
    messages = recorded(out)
    by_key = defaultdict(list)
    for m in messages:
        by_key[m.topic].append(m)
    for actor in ("pub-0", "pub-1"):
        sent = msgpack.unpackb((tmp_path / f"{actor}.msgpack").read_bytes(), raw=False)
        sent_by_key = defaultdict(list)
        for key, payload in sent:
            sent_by_key[key].append(payload)
        for key, payloads in sent_by_key.items():
            got = by_key[key]
            assert [m.data for m in got] == payloads, key  # identical bytes, same order, same count
            assert all(m.message_encoding == "msgpack" and m.schema_name == wire.decode(m.data).TYPE for m in got)
            assert all(m.publish_time == wire.decode(m.data).ts for m in got)  # publish time = "ts"
            assert all(m.log_time >= m.publish_time for m in got)  # log time = receive time
    events = [json.loads(m.data) for m in messages if m.topic.endswith("/membership")]
    for rig, actor in (("arm", "pub-0"), ("ptz", "pub-1")):
        mine = [e["event"] for e in events if e["component"] == actor and e["rig"] == rig]
        assert mine[0] == "join" and mine[-1] == "leave" and set(mine) == {"join", "leave"}, mine
    assert [m.topic for m in messages if m.topic.startswith("facefind/arm/stats/recorder")]  # its own stats

    # Foxglove mirrors: the live view's topics and protobuf schemas; the image is the frame as JPEG.
    with open(files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    image_key, notes_key = liveview.image_topic("arm", "pub-0"), liveview.annotations_topic("arm", "pub-0")
    assert image_key == "facefind/arm/transitions/pub-0/image"
    for topic, name in ((image_key, "foxglove.CompressedImage"), (notes_key, "foxglove.ImageAnnotations")):
        assert (schemas[topic].name, schemas[topic].encoding, encodings[topic]) == (name, "protobuf", "protobuf")
    assert schemas[image_key].data == CompressedImage.get_schema().data  # the SDK's FileDescriptorSet
    images = [m for m in messages if m.topic == image_key]
    first = wire.decode(by_key["facefind/arm/transitions/pub-0"][0].data)
    n_frames = sum(len(wire.decode(m.data).frames) for m in by_key["facefind/arm/transitions/pub-0"])
    assert len(images) == n_frames == len([m for m in messages if m.topic == notes_key])
    fields = [pb_fields(m.data) for m in images]
    assert all(f[IMAGE_FORMAT] == [b"jpeg"] for f in fields)
    assert fields[0][IMAGE_FRAME_ID] == [f"pub-0/episode-{first.episode}/step-{first.first_step}".encode()]
    decoded = [cv2.imdecode(np.frombuffer(f[IMAGE_DATA][0], np.uint8), cv2.IMREAD_UNCHANGED)
               for f in fields[:len(first.frames)]]
    # JPEG is lossy: the mirror shows the frame (the msgpack channel keeps it exactly). Uniform noise frames
    # are JPEG's worst case; camera frames come out far closer (test_mcaplog).
    assert all(d.shape == f.shape and np.abs(d.astype(int) - f).mean() < 20
               for d, f in zip(decoded, first.frames, strict=True))
    steps = [json.loads(m.data) for m in messages if m.topic == "facefind/arm/transitions/pub-0/step"]
    assert len(steps) == n_frames and steps[0]["action"] == int(first.actions[0]) + 1
    plots = [json.loads(m.data) for m in messages if m.topic == "facefind/arm/stats/pub-0/plot"]
    assert len(plots) == 6
    for p in plots:
        jsonschema.validate(p, json.loads(schemas["facefind/arm/stats/pub-0/plot"].data))
        assert "note" not in p and p["ok"] == 1
    assert plots[0]["loss"] is None  # NaN -> null


def test_mirror_worker_writes_the_live_views_messages(tmp_path):
    """The recorder's mirror of a segment is, byte for byte, what the live view sends for it at the same time
    stamp: the same JPEG CompressedImage and the same ImageAnnotations, on the same topics and schemas."""
    from services.recorder.recorder import MirrorWorker

    rng = np.random.default_rng(16)
    t = 3
    msg = wire.Transitions(
        rig="ptz", actor="actor-0", episode=7, first_step=5, frames=rng.integers(0, 256, (t + 1, 84, 84), np.uint8),
        actions=np.array([0, 3, 7], np.uint8), rewards=np.array([-0.05, -0.05, 1.0], np.float32),
        terminated=np.array([False, False, True]), truncated=np.zeros(t, bool), weights_version=np.full(t, 4),
        faces=np.array([[0.4, 0.4, 0.2, 0.2], [np.nan] * 4, [0.1, 0.1, 0.2, 0.2], [0.45, 0.45, 0.1, 0.1]],
                       np.float32))
    key, recv = bus.transitions_key("ptz", "actor-0"), 1_700_000_000_000_000_000
    with mcaplog.McapLogWriter(tmp_path / "m", wire.SCHEMAS) as writer:
        worker = MirrorWorker(writer, every=1, capacity=4)
        worker.offer("transitions", key, msg.encode(), recv)
        worker.close()
    assert (worker.dropped, worker.errors, worker.mirrored) == (0, 0, 3 * (t + 1))
    with open(writer.paths[0], "rb") as f:
        reader = make_reader(f)
        got = defaultdict(list)
        for schema, channel, m in reader.iter_messages():
            got[channel.topic].append((schema.name, schema.encoding, channel.message_encoding, m.log_time, m.data))
    image, notes = liveview.image_topic("ptz", "actor-0"), liveview.annotations_topic("ptz", "actor-0")
    assert {image, notes, liveview.step_topic("ptz", "actor-0")} <= set(got)
    assert {(s, e, me) for s, e, me, _, _ in got[image]} == {("foxglove.CompressedImage", "protobuf", "protobuf")}
    assert {(s, e, me) for s, e, me, _, _ in got[notes]} == {("foxglove.ImageAnnotations", "protobuf", "protobuf")}
    for i, ((*_, at, data), (*_, notes_at, notes_data)) in enumerate(zip(got[image], got[notes], strict=True)):
        ts = Timestamp(sec=at // 1_000_000_000, nsec=at % 1_000_000_000)
        assert at == notes_at == recv + i * 50_000_000  # one stamp per frame, the image and its annotations
        assert data == liveview.compressed_image(msg, i, ts).encode()  # the live view's bytes
        assert notes_data == liveview.annotations("ptz", msg, i, ts).encode()
        fields = pb_fields(data)
        assert fields[IMAGE_DATA][0][:3] == b"\xff\xd8\xff" and fields[IMAGE_FORMAT] == [b"jpeg"]
        jpeg_frame = cv2.imdecode(np.frombuffer(fields[IMAGE_DATA][0], np.uint8), cv2.IMREAD_UNCHANGED)
        assert jpeg_frame.shape == (84, 84)
        boxes = len(pb_fields(notes_data)[NOTES_POINTS])  # the centre cross, and the face box when there is one
        assert boxes == (1 if i == 1 else 2)
        assert len(pb_fields(notes_data)[NOTES_CIRCLES]) == 1 and len(pb_fields(notes_data)[NOTES_TEXTS]) == 2
    steps = [json.loads(d) for *_, d in got[liveview.step_topic("ptz", "actor-0")]]
    assert [s["action"] for s in steps] == [1, 4, 8, None] and steps[2]["outcome"] == "success"
    assert got[key] == []  # the raw msgpack channel is the recorder's Zenoh callback's, not the worker's


def test_mirror_worker_never_waits_and_counts_what_it_drops(tmp_path):
    from services.recorder.recorder import MirrorWorker

    rng = np.random.default_rng(1)
    payload = segment(rng, "arm", "a0", 0, 4).encode()
    with mcaplog.McapLogWriter(tmp_path / "d", wire.SCHEMAS) as writer:
        worker = MirrorWorker(writer, every=1, capacity=1)
        gate = threading.Event()  # the worker stalls on its first segment: the queue (1) fills, the rest drop
        real_mirror = worker._mirror
        worker._mirror = lambda *a: (gate.wait(10), real_mirror(*a))
        offers = threading.Thread(target=lambda: [worker.offer("transitions", "facefind/arm/transitions/a0",
                                                               payload, i) for i in range(20)])
        offers.start()
        offers.join(5)
        assert not offers.is_alive()  # offer never waited on the stalled worker
        gate.set()
        worker.close()
    assert worker.offered == 20 and 18 <= worker.dropped <= 19 and worker.errors == 0
    assert worker.mirrored == 3 * 5 * (20 - worker.dropped)  # image, annotations, step for each of 5 frames


def weights_message(version: int, run: str = "run-1") -> wire.Weights:
    from safetensors.numpy import save

    tensors = {"fc.weight": np.full((16, 8), version, np.float32), "fc.bias": np.arange(16, dtype=np.float32)}
    return wire.Weights(version=version, run=run, arch="test-arch", dtype="float32", tensors=save(tensors),
                        epsilon=0.5)


def test_weights_slimmer_keeps_every_header_and_tensors_once_per_interval(tmp_path):
    from services.recorder.recorder import WeightsSlimmer

    key = bus.weights_key("ptz")
    base = 1_700_000_000_000_000_000
    sent = [(v, weights_message(v).encode(), base + v * 10 * 10**9) for v in range(14)]  # one every 10 s
    with mcaplog.McapLogWriter(tmp_path / "w", wire.SCHEMAS) as writer:
        slim = WeightsSlimmer(writer, every_s=60, capacity=32)  # a burst: the test offers faster than it hashes
        for _, payload, recv in sent:
            slim.offer(key, payload, recv)
        slim.offer(key, b"\xc1 not weights", base + 141 * 10**9)  # not decodable: kept as received
        slim.close()
    messages = list(mcaplog.iter_messages(writer.paths[0]))
    full = [m for m in messages if m.topic == key]
    headers = [json.loads(m.data) for m in messages if m.topic == key + "/header"]
    assert [wire.decode(m.data).version for m in full[:-1]] == [0, 6, 12]  # at 0 s, 60 s, 120 s
    assert full[-1].data == b"\xc1 not weights" and slim.invalid == 1
    assert [m.data for m in full[:-1]] == [sent[v][1] for v in (0, 6, 12)]  # byte for byte
    assert [h["version"] for h in headers] == list(range(14))
    assert [h["tensors_recorded"] for h in headers] == [v in (0, 6, 12) for v in range(14)]
    schema = next(m for m in messages if m.topic == key + "/header").schema_name
    assert schema == mcaplog.WEIGHTS_HEADER_SCHEMA_NAME
    for h, (_, payload, _) in zip(headers, sent, strict=True):
        msg = wire.decode(payload)
        assert h["sha256"] == hashlib.sha256(msg.tensors).hexdigest()
        assert (h["run"], h["arch"], h["dtype"], h["epsilon"], h["ts"]) == ("run-1", "test-arch", "float32", 0.5,
                                                                              msg.ts)
        assert h["payload_bytes"] == len(payload) and h["tensor_bytes"] == len(msg.tensors)
        jsonschema.validate(h, mcaplog.WEIGHTS_HEADER_SCHEMA)
    assert (slim.full, slim.headers, slim.dropped) == (3, 14, 0)

    with mcaplog.McapLogWriter(tmp_path / "all", wire.SCHEMAS) as writer:  # --weights-every all
        slim = WeightsSlimmer(writer, every_s=None)
        for _, payload, recv in sent[:4]:
            slim.offer(key, payload, recv)
        slim.close()
    assert sum(m.topic == key for m in mcaplog.iter_messages(writer.paths[0])) == 4


def test_weights_slimmer_drops_and_counts_when_its_queue_is_full():
    from services.recorder.recorder import WeightsSlimmer

    class StuckWriter:  # the writer thread's stand-in: the first full write blocks until released
        def __init__(self):
            self.release, self.entered = threading.Event(), threading.Event()
            self.drops: list[str] = []

        def write(self, key, payload, recv_ns):
            self.entered.set()
            assert self.release.wait(20)
            return True

        def write_json(self, *args, **kwargs):
            return True

        def note_drop(self, topic):
            self.drops.append(topic)

    writer = StuckWriter()
    slim = WeightsSlimmer(writer, every_s=None, capacity=1)
    key = bus.weights_key("arm")
    payload = weights_message(1).encode()
    slim.offer(key, payload, 1)
    assert writer.entered.wait(20)  # the thread holds message 1
    slim.offer(key, payload, 2)  # waits in the queue
    slim.offer(key, payload, 3)  # no room: dropped, counted, never blocking the caller
    assert (slim.offered, slim.dropped, writer.drops) == (3, 1, [key])
    writer.release.set()
    slim.close()
    assert (slim.full, slim.headers) == (2, 2)


def _inspect(*argv: str) -> tuple[int, str]:
    parser = argparse.ArgumentParser()
    replaytool.add_inspect_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["inspect", *argv])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = args.func(args)
    return rc, buf.getvalue()


def test_sigkill_keeps_everything_before_the_last_flush(router, tmp_path):
    out = tmp_path / "rec"
    recorder = start_recorder(router, out, "--rig", "arm")
    rng = np.random.default_rng(3)
    try:
        with bus.open_session("client", connect=[router]) as session:
            stats = RecorderStats(session, "arm")
            stats.wait_for(lambda v: True, 30, "anything (recorder up)")
            key = bus.transitions_key("arm", "a0")
            pub, other = bus.declare_publisher(session, key), bus.declare_publisher(session, "facefind/ptz/eval")
            assert bus.wait_for_subscribers(pub, 20)
            before = [segment(rng, "arm", "a0", i, 20).encode() for i in range(10)]
            for payload in before:
                pub.put(payload)
            other.put(b"another rig: not recorded with --rig arm")
            written = stats.wait_for(lambda v: v["received"] >= len(before) and v["backlog"] == 0, 20,
                                     "the first batch written")["written"]
            stats.wait_for(lambda v: v["flushed"] >= written, 20, "the first batch flushed")
            for i in range(10, 15):  # in flight or unflushed when the recorder dies
                pub.put(segment(rng, "arm", "a0", i, 20).encode())
            recorder.send_signal(signal.SIGKILL)
            recorder.wait(10)
    finally:
        recorder.kill()
        recorder.wait(10)

    (path,) = sorted(out.glob("*.mcap"))
    summary = mcaplog.summarize(path)
    assert not summary["finished"]
    got = [m.data for m in mcaplog.iter_messages(path, topics=[key])]
    assert got[:len(before)] == before  # everything before the last flush, byte for byte
    assert not [m for m in mcaplog.iter_messages(path) if m.topic.startswith("facefind/ptz")]

    rc, text = _inspect(str(path))
    assert rc == 0 and "TRUNCATED" in text and f"{summary['messages']} messages recovered" in text
    fixed = tmp_path / "fixed.mcap"
    rc, text = _inspect(str(path), "--recover", str(fixed))
    assert rc == 0 and f"recovered {summary['messages']} messages" in text
    s = mcaplog.summarize(fixed)
    assert s["finished"] and s["messages"] == summary["messages"]
    assert [m.data for m in mcaplog.iter_messages(fixed, topics=[key])] == got


def test_recorder_cli_refuses_bad_arguments():
    from services.recorder.recorder import parse_args

    for bad in (["--flush-s", "0"], ["--id", "a/b"], ["--rotate-mb", "-1"], ["--listen", "tcp/127.0.0.1:1"],
                ["--weights-every", "often"], ["--weights-every", "-5"], ["--max-total-mb", "100", "--rotate-mb", "80"],
                ["--max-total-mb", "100", "--rotate-mb", "0"], ["--progress-every", "-1"]):
        with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
            parse_args(bad)
    cfg = parse_args(["--rig", "ptz", "--rotate-mb", "0", "--max-total-mb", "0", "--no-mirrors"])
    assert cfg.key == "facefind/ptz/**" and cfg.rotate_mb is None and not cfg.mirrors
    assert cfg.presence_rigs == ("ptz",) and parse_args([]).presence_rigs == wire.RIGS
    d = parse_args([])
    assert (d.weights_every_s, d.max_total_mb, d.rotate_mb, d.progress_every_s) == (120.0, 2048.0, 512.0, 30.0)
    assert parse_args(["--weights-every", "all"]).weights_every_s is None
    assert parse_args(["--weights-every", "0"]).weights_every_s is None
    assert parse_args(["--weights-every", "30"]).weights_every_s == 30.0
    assert parse_args(["--max-total-mb", "2000"]).rotate_mb == 500  # files small enough for retention to work
    assert parse_args(["--max-total-mb", "2000", "--rotate-mb", "100"]).rotate_mb == 100


def test_restarted_recorder_goes_on_numbering_and_slims_weights(router, tmp_path):
    """SIGKILL, then a restart on the same --out: a new file with the next number (the cut one stays readable);
    weights: a header for every version, tensors for the first of each incarnation (default --weights-every)."""
    out = tmp_path / "rec"
    key = bus.weights_key("arm")
    sent: list[bytes] = []

    def publish_weights(session, stats: RecorderStats, versions: range) -> dict:
        pub = bus.declare_publisher(session, key)
        try:
            assert bus.wait_for_subscribers(pub, 20)
            for v in versions:
                sent.append(weights_message(v).encode())
                pub.put(sent[-1])
            return stats.wait_for(lambda s: s["weights/headers"] == len(versions) and s["backlog"] == 0
                                  and s["flushed"] >= s["written"], 20, f"{len(versions)} weights headers flushed")
        finally:
            pub.undeclare()

    recorder = start_recorder(router, out, "--rig", "arm", "--progress-every", "0.2")
    try:
        with bus.open_session("client", connect=[router]) as session:
            stats = RecorderStats(session, "arm")
            stats.wait_for(lambda v: True, 30, "anything (recorder up)")
            first = publish_weights(session, stats, range(5))
            assert first["weights/full"] == 1 and first["mb_written"] > 0
            recorder.send_signal(signal.SIGKILL)
            recorder.wait(10)
            (cut,) = sorted(out.glob("*.mcap"))
            cut_bytes = cut.read_bytes()
            recorder = start_recorder(router, out, "--rig", "arm", "--progress-every", "0.2")
            stats.wait_for(lambda v: v["weights/headers"] == 0, 30, "the new recorder up")
            publish_weights(session, stats, range(5, 8))
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(30) == 0
    finally:
        recorder.kill()
        recorder.wait(10)

    files = sorted(out.glob("*.mcap"))
    assert [f.name for f in files] == [cut.name, cut.name.replace("-0000.mcap", "-0001.mcap")]
    assert files[0].read_bytes() == cut_bytes  # the cut file was not touched
    assert not mcaplog.summarize(files[0])["finished"] and mcaplog.summarize(files[1])["finished"]
    log = (tmp_path / "rec.log").read_text()
    assert "resumed: numbering goes on at 0001" in log
    progress = [line for line in log.splitlines() if line.startswith("recorder: messages ")]
    assert progress and all(k in progress[-1] for k in ("MB ", "MB/h ", "drops 0", "files 1", "weights "))

    messages = recorded(out)
    full = [wire.decode(m.data) for m in messages if m.topic == key]
    headers = [json.loads(m.data) for m in messages if m.topic == key + "/header"]
    assert [w.version for w in full] == [0, 5]  # the first of each incarnation: nothing since the last 60 s
    assert [h["version"] for h in headers] == list(range(8))  # every version that went out
    assert [h["sha256"] for h in headers] == [hashlib.sha256(wire.decode(p).tensors).hexdigest() for p in sent]

    rc, text = _inspect(str(out))
    assert rc == 0 and "TRUNCATED" in text and f"{files[1]}: finished" in text
    assert f"weights {key}: 8 versions recorded; 2 in full (0, 5); 6 header-only, not re-publishable " \
           "(1, 2, 3, 4, 6, 7)" in text
