"""`facefind replay` and `facefind inspect` on recordings written with McapLogWriter (the recorder's writer).

Bus tests run a router in this process on a free loopback port; waits are on conditions with deadlines.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from netutil import free_port
from PIL import Image

from facefind_common.core.mdp import TAU
from facefind_common.ops import replaytool
from facefind_common.recording import mcaplog
from facefind_common.recording.mcaplog import LoggedMessage, McapLogWriter
from facefind_common.transport import bus, wire

pytestmark = pytest.mark.timeout(90)
BASE_NS = 1_600_000_000_000_000_000  # in the past: the writer's closing drops record comes last



def run_cli(*argv: str) -> tuple[int, str]:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    replaytool.add_replay_parser(sub)
    replaytool.add_inspect_parser(sub)
    args = parser.parse_args(list(argv))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = args.func(args)
    return rc, buf.getvalue()


def frames_for(episode: int, t: int) -> np.ndarray:
    """Distinct, recognisable frames: frame k of episode e is filled with 10 * k + e (plus a gradient)."""
    base = (np.arange(t + 1, dtype=np.uint8) * 10 + episode)[:, None, None]
    return (base + np.arange(84, dtype=np.uint8)[None, None, :] // 8).astype(np.uint8).repeat(84, 1)


def segment(actor: str, episode: int, first_step: int, t: int, end: bool, frames=None, rig: str = "arm",
            faces=None) -> wire.Transitions:
    return wire.Transitions(
        rig=rig, actor=actor, episode=episode, first_step=first_step, faces=faces,
        frames=frames_for(episode, t) if frames is None else frames,
        actions=(np.arange(t) + first_step) % 8, rewards=np.where(np.arange(t) == t - 1, 1.0, -0.05) if end
        else np.full(t, -0.05), terminated=np.arange(t) == t - 1 if end else np.zeros(t, bool),
        truncated=np.zeros(t, bool), weights_version=np.zeros(t, np.int64), ts=BASE_NS + first_step + 1)


def write_recording(path: Path) -> list[tuple[str, bytes, int]]:
    """A recording as the recorder writes it: bus messages, a garbage payload, and recorder-made JSON.
    Returns the bus messages (topic, payload, log time) in file order."""
    bus_msgs = []
    with McapLogWriter(path, wire.SCHEMAS) as w:
        t = BASE_NS
        for i in range(6):
            for actor in ("a0", "a1"):
                t += 10_000_000
                msg = segment(actor, i, 0, 1 + i, end=True)
                bus_msgs.append((bus.transitions_key("arm", actor), msg.encode(), t))
                t += 1_000_000
                ep = wire.EpisodeStats(rig="arm", actor=actor, episode=i, steps=1 + i, episode_return=0.5,
                                       success=i >= 3, epsilon=0.1, weights_version=-1, ts=t)
                bus_msgs.append((bus.episodes_key("arm", actor), ep.encode(), t))
            t += 1_000_000
            bus_msgs.append((bus.stats_key("arm", "learner"),
                             wire.Stats(component="learner", values={"i": i}, ts=t).encode(), t))
        t += 1_000_000
        bus_msgs.append(("facefind/arm/junk", b"\xc1 not msgpack", t))
        for topic, payload, log_ns in bus_msgs:
            assert w.write(topic, payload, recv_ns=log_ns)
        w.write_event("facefind/arm/membership", {"event": "join", "component": "a0"}, recv_ns=BASE_NS)
        w.write_stats("facefind/arm/stats/learner/plot", {"i": 1}, recv_ns=BASE_NS + 5)
    return bus_msgs


@pytest.fixture
def recording(tmp_path) -> tuple[Path, list[tuple[str, bytes, int]]]:
    msgs = write_recording(tmp_path / "rec")
    return tmp_path / "rec-0000.mcap", msgs


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session("router", listen=[endpoint]):
        yield endpoint


class Collector:
    """Everything published on facefind/** (a direct callback: never blocks Zenoh)."""

    def __init__(self, session):
        self.got: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber("facefind/**", zenoh.handlers.Callback(self._on, indirect=False))

    def _on(self, sample) -> None:
        with self.cond:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, n: int, timeout: float = 15.0) -> list[tuple[str, bytes]]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.got) >= n, timeout), f"got {len(self.got)} of {n}"
            return list(self.got)


# ---------------------------------------------------------------------------------------------- replay


def test_replay_republishes_identical_bytes_in_order(router, recording):
    path, msgs = recording
    with bus.open_session("client", connect=[router]) as sub_session, \
            bus.open_session("client", connect=[router]) as pub_session:
        collector = Collector(sub_session)
        # Experience and episodes: BLOCK at one priority, so the order across keys holds too.
        wanted = [(t, p) for t, p, _ in msgs if "/transitions/" in t or "/episodes/" in t]
        report = replaytool.replay(pub_session, [path], topics=["facefind/*/transitions/*", "*/episodes/**"],
                                   speed=0, wait_s=20)
        assert report.published == len(wanted) and not report.unmatched
        got = collector.wait_for(len(wanted))
        assert got == wanted


def test_replay_cli_filters_by_topic_and_time_and_skips_recorder_json(router, recording):
    path, msgs = recording
    start_s, end_s = 0.05, 0.2
    first = BASE_NS  # the file starts with the (recorder-made) membership event, before any bus message
    in_range = [(t, p) for t, p, log in msgs if first + start_s * 1e9 <= log < first + end_s * 1e9]
    wanted = [(t, p) for t, p in in_range if t.startswith("facefind/arm/stats/") or t.endswith("junk")]
    assert 0 < len(wanted) < sum(1 for t, _, _ in msgs if "stats" in t or "junk" in t)
    with bus.open_session("client", connect=[router]) as sub_session:
        collector = Collector(sub_session)
        rc, text = run_cli("replay", str(path.parent), "--connect", router, "--topic", "facefind/arm/stats/**",
                           "--topic", "*junk*", "--start", str(start_s), "--end", str(end_s), "--speed", "4",
                           "--keep-order", "--wait", "20")  # stats (DATA_LOW) and junk (DATA) in one order
        assert rc == 0, text
        got = collector.wait_for(len(wanted))
    assert got == wanted  # the stats plot mirror and the membership event (JSON) are not bus messages
    assert f"replay: {len(wanted)} messages" in text

    rc, text = run_cli("replay", str(path), "--connect", router, "--topic", "facefind/nothing/**", "--fast")
    assert rc == 0 and "replay: 0 messages" in text  # nothing matches: nothing sent


def weights_recording(path: Path) -> list[bytes]:
    """Weights as the recorder leaves them with --weights-every: versions 0..5 sent, tensors of 0 and 5 kept,
    a header for each; and a message on the weights key that does not decode (NaN tensors). Returns the
    full payloads that are fit to re-publish."""
    from safetensors.numpy import save

    from services.recorder.recorder import weights_header

    key = bus.weights_key("arm")
    full = []
    with McapLogWriter(path, wire.SCHEMAS) as w:
        for v in range(6):
            t = BASE_NS + v * 1_000_000
            msg = wire.Weights(version=v, run="r1", arch="a", dtype="float32",
                               tensors=save({"w": np.full(4, v, np.float32)}), ts=t)
            payload = msg.encode()
            kept = v in (0, 5)
            if kept:
                assert w.write(key, payload, recv_ns=t)
                full.append(payload)
            assert w.write_json(key + "/header", weights_header(msg, len(payload), kept),
                                mcaplog.WEIGHTS_HEADER_SCHEMA_NAME, publish_ns=t, recv_ns=t)
        nan = msgpack.packb({"t": "weights", "v": wire.Weights.VERSION, "ts": BASE_NS + 9_000_000, "version": 9,
                             "run": "r1", "arch": "a", "dtype": "float32",
                             "tensors": save({"w": np.full(4, np.nan, np.float32)})})  # valid but for the NaN
        assert w.write(key, nan, recv_ns=BASE_NS + 9_000_000)
    with McapLogWriter(path, wire.SCHEMAS) as w:  # the next file (-0001): header-only versions, no tensors
        for v in (6, 7):
            t = BASE_NS + 10_000_000 + v * 1_000_000
            msg = wire.Weights(version=v, run="r1", arch="a", dtype="float32",
                               tensors=save({"w": np.full(4, v, np.float32)}), ts=t)
            assert w.write_json(key + "/header", weights_header(msg, len(msg.encode()), False),
                                mcaplog.WEIGHTS_HEADER_SCHEMA_NAME, publish_ns=t, recv_ns=t)
    return full


def test_replay_republishes_full_weights_only_and_says_which(router, tmp_path):
    full = weights_recording(tmp_path / "w")
    key = bus.weights_key("arm")
    with bus.open_session("client", connect=[router]) as sub_session:
        collector = Collector(sub_session)
        rc, text = run_cli("replay", str(tmp_path), "--connect", router, "--fast", "--keep-order", "--wait", "20")
        assert rc == 0, text
        got = collector.wait_for(len(full))
    assert got[:2] == [(key, p) for p in full]  # versions 0 and 5, byte for byte
    # ... and nothing else was put (no header record, no broken Weights): the replay's own count
    assert f"replay: 2 messages ({sum(map(len, full)) / 1e6:.1f} MB)" in text
    assert (f"replay: weights {key}: 8 versions recorded; 2 re-published in full (0, 5); 6 header-only, "
            "not re-publishable (1, 2, 3, 4, 6, 7); 1 undecodable, skipped") in text

    rc, text = run_cli("inspect", str(tmp_path))
    assert rc == 0
    assert (f"weights {key}: 8 versions recorded; 2 in full (0, 5); 6 header-only, not re-publishable "
            "(1, 2, 3, 4, 6, 7)") in text
    rc, out = run_cli("inspect", str(tmp_path), "--json")
    info = json.loads(out)["weights"][key]
    assert (info["versions"], info["full"], info["header_only"], info["undecodable"]) == \
        (8, [0, 5], [1, 2, 3, 4, 6, 7], 1)


def _messages(log_s: list[float]) -> list[LoggedMessage]:
    return [LoggedMessage("k", "stats", "msgpack", BASE_NS + int(s * 1e9), 0, i, b"") for i, s in enumerate(log_s)]


def test_paced_keeps_the_original_gaps_divided_by_speed():
    now = [100.0]
    yielded = []

    def sleep(dt):
        assert dt > 0
        now[0] += dt

    for m in replaytool.paced(_messages([0.0, 0.5, 1.5, 1.5, 1.2]), 2.0, clock=lambda: now[0], sleep=sleep):
        yielded.append((m.sequence, round(now[0] - 100.0, 6)))
    assert yielded == [(0, 0.0), (1, 0.25), (2, 0.75), (3, 0.75), (4, 0.75)]  # late ones go at once

    now[0] = 0.0
    assert len(list(replaytool.paced(_messages([0.0, 5.0, 9.0]), 0, clock=lambda: now[0], sleep=sleep))) == 3
    assert now[0] == 0.0  # speed 0: no waiting at all
    stop = threading.Event()
    stop.set()
    assert list(replaytool.paced(_messages([0.0, 1.0]), 1.0, clock=lambda: now[0], sleep=sleep, stop=stop)) == []
    with pytest.raises(ValueError):
        list(replaytool.paced(_messages([0.0]), -1.0))


class FakeLearner:
    """Publishes learner-like Stats (wanted_transitions, inserted, run) and a learner token, and counts what
    arrives. `wanted` grows by 60 whenever it is reached; after 200 steps it 'restarts' (a new run id, its
    counts back to 0). Records how far the sender ever got ahead of `wanted`."""

    def __init__(self, session):
        self.inbox = bus.Inbox(session, bus.transitions_key("arm"), capacity=1024, expect=wire.Transitions)
        self.pub = bus.declare_publisher(session, bus.stats_key("arm", "learner"))
        self.token = bus.declare_alive(session, "arm", "learner")
        self.run, self.wanted, self.inserted, self.total = "fake.0", 50, 0, 0
        self.worst_lead = -10**9  # max of inserted - wanted over every arrival
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _publish(self) -> None:
        self.pub.put(wire.Stats(component="learner", values={
            "wanted_transitions": self.wanted, "inserted": self.inserted, "run": self.run,
            "updates_per_s": 0.0}).encode())

    def _loop(self) -> None:
        last = 0.0
        while not self.stop.is_set():
            changed = False
            for msg in self.inbox.drain():
                self.inserted += msg.n_steps
                self.total += msg.n_steps
                self.worst_lead = max(self.worst_lead, self.inserted - self.wanted)
                changed = True
            if self.run == "fake.0" and self.total >= 200:
                self.run, self.inserted, self.wanted = "fake.1", 0, 50
            elif self.inserted >= self.wanted:
                self.wanted += 60
            if changed or time.monotonic() - last > 0.05:
                self._publish()
                last = time.monotonic()
            self.stop.wait(0.005)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.inbox.close()
        self.token.undeclare()


def test_train_replay_is_paced_by_the_learner_credit(router, tmp_path):
    with McapLogWriter(tmp_path / "exp", wire.SCHEMAS) as w:
        for i in range(20):
            w.write(bus.transitions_key("arm", "a0"), segment("a0", i, 0, 20, end=True).encode(),
                    recv_ns=BASE_NS + i * 1_000_000)
    with bus.open_session("client", connect=[router]) as learner_session, \
            bus.open_session("client", connect=[router]) as session:
        fake = FakeLearner(learner_session)
        credit = replaytool.LearnerCredit(session, "arm", timeout_s=10)
        stop = threading.Event()
        watchdog = threading.Timer(30, stop.set)  # a stalled credit must fail the test, not hang it
        watchdog.start()
        try:
            assert credit.wait_ready(stop)
            report = replaytool.replay(session, [tmp_path / "exp-0000.mcap"], speed=0, credit=credit, stop=stop,
                                       wait_s=20)
            assert not report.stopped, "replay stalled on the learner's credit"
            assert credit.wait_caught_up(10, idle=False)
        finally:
            watchdog.cancel()
            credit.close()
            fake.close()
    assert report.steps == 400 and fake.total == 400
    assert fake.run == "fake.1"  # it went on after the restart
    assert fake.worst_lead < 20  # never more than one segment beyond what the learner wanted


def test_train_without_a_learner_fails_clearly(router, recording):
    path, _ = recording
    rc_text = io.StringIO()
    with contextlib.redirect_stderr(rc_text):
        rc, _ = run_cli("replay", str(path), "--train", "--connect", router, "--learner-timeout", "0.5")
    assert rc == 1 and "no learner on the bus" in rc_text.getvalue()


def test_train_with_a_real_learner(recording, tmp_path):
    """--train --run-dir: its own router and services.learner; the learner gets every step and trains at
    the replay ratio (32 samples per transition / batch 32 = one update per step past the learning_starts
    warm-up), then checkpoints."""
    path = tmp_path / "exp"
    with McapLogWriter(path, wire.SCHEMAS) as w:
        for i in range(10):
            w.write(bus.transitions_key("arm", "a0"), segment("a0", i, 0, 10, end=True).encode(),
                    recv_ns=BASE_NS + i * 1_000_000)
    run_dir = tmp_path / "run"
    rc, text = run_cli("replay", str(tmp_path / "exp-0000.mcap"), "--train", "--run-dir", str(run_dir),
                       "--set", "learning_starts=50", "--set", "replay_size=1000")
    assert rc == 0, text
    assert "100 steps sent, learner inserted 100, updates 50," in text  # the first 50 are warm-up
    assert (run_dir / "checkpoint").exists()


# ---------------------------------------------------------------------------------------------- inspect


def test_inspect_summary_episodes_and_success_over_time(recording):
    path, msgs = recording
    rc, text = run_cli("inspect", str(path), "--buckets", "2")
    assert rc == 0
    assert f"{path}: finished" in text and "facefind/arm/transitions/a0" in text
    assert "episodes: 12 (arm/a0 6, arm/a1 6); success 0.500" in text
    rc, out = run_cli("inspect", str(path), "--json", "--buckets", "2")
    info = json.loads(out)
    assert info["messages"] == len(msgs) + 2 + 1  # + the two JSON records + the drops record
    over_time = info["episodes"]["over_time"]
    assert [b["episodes"] for b in over_time] == [6, 6] and [b["success_rate"] for b in over_time] == [0.0, 1.0]


def test_inspect_episode_exports_png_and_gif(tmp_path):
    with McapLogWriter(tmp_path / "rec", wire.SCHEMAS) as w:
        # episode 4 of a0 cut in two segments (12 + 8 steps); the second starts on the first's last frame
        frames = frames_for(4, 20)
        faces = np.full((21, 4), np.nan, np.float32)
        faces[5] = faces[16] = (0.25, 0.25, 0.5, 0.5)  # a face box on frames 5 and 16 only
        for seg in (segment("a0", 4, 0, 12, end=False, frames=frames[:13], faces=faces[:13]),
                    segment("a0", 4, 12, 8, end=True, frames=frames[12:], faces=faces[12:]),
                    segment("a1", 4, 0, 3, end=True), segment("a0", 5, 0, 2, end=True)):
            w.write(bus.transitions_key("arm", seg.actor), seg.encode())
    path = tmp_path / "rec-0000.mcap"
    out = tmp_path / "fig"
    rc = 0
    with contextlib.redirect_stderr(io.StringIO()) as err:
        rc, _ = run_cli("inspect", str(path), "--episode", "4", "--out", str(out))
    assert rc == 1 and "arm/a0, arm/a1" in err.getvalue()  # ambiguous without --actor
    rc, text = run_cli("inspect", str(path), "--episode", "4", "--actor", "a0", "--out", str(out), "--scale", "2",
                       "--cols", "7")
    assert rc == 0, text
    png, gif = out / "arm-a0-episode-4.png", out / "arm-a0-episode-4.gif"
    rgb = np.asarray(Image.open(png).convert("RGB"))
    with Image.open(gif) as g:
        assert g.n_frames == 21
        tile_h = g.size[1] + 4
    # The strip holds the 21 frames (no frame doubled at the cut) in order, upscaled 2x, 7 to a row, and the
    # recorded face boxes (green) where there are faces.
    tile_w = 84 * 2 + 4

    def tile(k: int) -> np.ndarray:
        r, c = divmod(k, 7)
        return rgb[r * tile_h:r * tile_h + 168, c * tile_w:c * tile_w + 168]

    keep = np.ones((168, 168), bool)  # outside the image centre's cross and the tau circle drawn over it
    r = int(TAU * 2 * 168) + 2
    keep[84 - r:84 + r, 84 - r:84 + r] = False
    for k in (0, 12, 13, 20):
        assert np.array_equal(tile(k)[..., 0][keep], np.kron(frames[k], np.ones((2, 2), np.uint8))[keep]), k
    for k in (5, 16):
        green = (tile(k)[..., 1] > 200) & (tile(k)[..., 0] < 50)
        assert green[42, 42:126].all() and green[42:126, 42].all(), k  # the box's top and left edges
    meta = json.loads((out / "arm-a0-episode-4.json").read_text())
    assert meta["steps"] == 20 and meta["terminated"] and meta["complete"] and meta["actions"][:3] == [0, 1, 2]
    assert meta["faces"][5] == [0.25, 0.25, 0.5, 0.5] and meta["faces"][6] == [None] * 4


def test_face_box_is_drawn_when_recorded():
    frames = np.full((3, 84, 84), 128, np.uint8)
    faces = np.array([[0.25, 0.25, 0.5, 0.5], [np.nan] * 4, [0.0, 0.0, 0.5, 0.5]], np.float32)
    ep = replaytool.EpisodeFrames("ptz", "a0", 0, frames, np.array([1, 2]), np.array([-0.05, 1.0]),
                                  True, False, faces, True)
    images = [np.asarray(im) for im in replaytool.annotated_frames(ep, scale=1)]
    green = (images[0][..., 1] > 200) & (images[0][..., 0] < 50)
    assert green[21, 21:63].all() and green[21:63, 21].all() and not green[42, 42]  # the box outline
    assert not ((images[1][..., 1] > 200) & (images[1][..., 0] < 50)).any()  # NaN: no face, no box


def test_inspect_and_replay_refuse_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        replaytool.recording_files(tmp_path / "nope.mcap")
    with pytest.raises(FileNotFoundError):
        replaytool.recording_files(tmp_path)  # a folder without recordings
    with pytest.raises(ValueError):
        list(mcaplog.iter_messages(_write(tmp_path / "x.mcap", b"not an mcap file")))


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path
