"""The recorder service, as separate processes on loopback: a router, the recorder, publisher processes.

Every wait is on a condition (the recorder's own stats, a process's output) with a deadline.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from netutil import free_port

from facefind_common import bus, mcaplog, replaytool, wire

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
pytestmark = pytest.mark.timeout(90)




@pytest.fixture
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "facefind_common.bus", "router", "--listen", endpoint],
                            stdout=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    try:
        assert "router listening" in proc.stdout.readline()
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()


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
    from facefind_common import bus, wire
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

    # Foxglove mirrors validate against the schemas stored in the file and hold the frames exactly.
    with open(files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {c.topic: json.loads(summary.schemas[c.schema_id].data) for c in summary.channels.values()}
    image_key = "facefind/arm/transitions/pub-0/image"
    images = [m for m in messages if m.topic == image_key]
    first = wire.decode(by_key["facefind/arm/transitions/pub-0"][0].data)
    assert len(images) == sum(len(wire.decode(m.data).frames) for m in by_key["facefind/arm/transitions/pub-0"])
    for m in images[:4]:
        msg = json.loads(m.data)
        jsonschema.validate(msg, schemas[image_key])
        assert schemas[image_key]["title"] == "foxglove.CompressedImage"
    decoded = [cv2.imdecode(np.frombuffer(base64.b64decode(json.loads(m.data)["data"]), np.uint8),
                            cv2.IMREAD_UNCHANGED) for m in images[:len(first.frames)]]
    assert all(np.array_equal(d, f) for d, f in zip(decoded, first.frames, strict=True))
    plots = [json.loads(m.data) for m in messages if m.topic == "facefind/arm/stats/pub-0/plot"]
    assert len(plots) == 6
    for p in plots:
        jsonschema.validate(p, schemas["facefind/arm/stats/pub-0/plot"])
        assert "note" not in p and p["ok"] == 1
    assert plots[0]["loss"] is None  # NaN -> null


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

    for bad in (["--flush-s", "0"], ["--id", "a/b"], ["--rotate-mb", "-1"], ["--listen", "tcp/127.0.0.1:1"]):
        with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
            parse_args(bad)
    cfg = parse_args(["--rig", "ptz", "--rotate-mb", "0", "--no-mirrors"])
    assert cfg.key == "facefind/ptz/**" and cfg.rotate_mb is None and not cfg.mirrors
    assert cfg.presence_rigs == ("ptz",) and parse_args([]).presence_rigs == wire.RIGS
