"""MCAP recorder: exact round trip, times, zstd chunks, kill safety, rotation, drops, Foxglove mirrors,
and reading/recovering truncated files."""

from __future__ import annotations

import base64
import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import jsonschema
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from facefind_common.recording import mcaplog
from facefind_common.recording.mcaplog import McapLogConfig, McapLogWriter

SCHEMAS = {
    "transition": {"title": "transition", "type": "object", "required": ["t", "v", "ts"]},
    "stats": {"title": "stats", "type": "object"},
}
REPO = Path(__file__).resolve().parents[1]


def wire(msg_type: str, ts: int | None, **fields) -> bytes:
    msg = {"t": msg_type, "v": 1, **({} if ts is None else {"ts": ts}), **fields}
    return msgpack.packb(msg, use_bin_type=True)


def wait_until(condition, timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def write_sample(prefix: Path, n: int = 300, **config) -> tuple[McapLogWriter, list[tuple[str, bytes, int, int]]]:
    """A finished file with two wire types on three keys, garbage, and messages without "ts".
    Returns the writer and the (topic, payload, log_ns, publish_ns) expected, in write order."""
    cfg = McapLogConfig(**config)
    expected = []
    base = 1_700_000_000_000_000_000
    rng = np.random.default_rng(0)
    with McapLogWriter(prefix, SCHEMAS, cfg) as w:
        for i in range(n):
            recv = base + i * 1_000_000
            if i % 3 == 0:
                topic, payload, pub = (
                    "facefind/sim/transitions/a0",
                    wire("transition", recv - 500, i=i, obs=rng.bytes(2000)),
                    recv - 500,
                )
            elif i % 3 == 1:
                topic, payload, pub = "facefind/sim/transitions/a1", wire("transition", recv - 700, i=i), recv - 700
            elif i % 9 == 2:
                topic, payload, pub = "facefind/sim/stats/learner", wire("stats", None, i=i), recv  # no "ts"
            else:
                topic, payload, pub = "facefind/sim/junk", bytes([0xC1]) + rng.bytes(20), recv  # garbage
            assert w.write(topic, payload, recv_ns=recv)
            expected.append((topic, payload, recv, pub))
    return w, expected


# ---------------------------------------------------------------------------------------------- peeking


def test_peek_reads_type_and_ts_and_tolerates_garbage():
    assert mcaplog.peek_type_and_ts(wire("transition", 123, obs=b"x" * 200_000)) == ("transition", 123)
    assert mcaplog.peek_type_and_ts(msgpack.packb({"v": 1, "ts": 5, "t": "stats"})) == ("stats", 5)
    assert mcaplog.peek_type_and_ts(wire("stats", None)) == ("stats", None)
    assert mcaplog.peek_type_and_ts(msgpack.packb({"t": "x", "ts": -1})) == ("x", None)
    assert mcaplog.peek_type_and_ts(msgpack.packb({"t": "x", "ts": True})) == ("x", None)
    assert mcaplog.peek_type_and_ts(msgpack.packb({"t": 7, "ts": 1.5})) == (None, None)
    assert mcaplog.peek_type_and_ts(msgpack.packb([1, 2, 3])) == (None, None)
    assert mcaplog.peek_type_and_ts(b"") == (None, None)
    assert mcaplog.peek_type_and_ts(b"\xc1\xc1") == (None, None)
    # Only the bytes up to "t" and "ts" are read: a later truncation is not seen (the payload is stored as is).
    assert mcaplog.peek_type_and_ts(wire("transition", 9, obs=b"y" * 1000)[:25]) == ("transition", 9)
    assert mcaplog.peek_type_and_ts(msgpack.packb({"obs": b"z" * 1000, "t": "a", "ts": 1})[:50]) == (None, None)
    assert mcaplog.peek_type_and_ts(b"\x81\xa1t\xa3\xff\xfe\xfd") == (None, None)  # invalid UTF-8 type


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_peek_never_raises(data):
    msg_type, ts = mcaplog.peek_type_and_ts(data)
    assert msg_type is None or isinstance(msg_type, str)
    assert ts is None or isinstance(ts, int)


# ------------------------------------------------------------------------------------------- round trip


def test_round_trip_bytes_counts_times_and_zstd(tmp_path):
    w, expected = write_sample(tmp_path / "rec", chunk_size=16_000)
    [path] = w.paths
    assert path.name == "rec-0000.mcap"

    got = [m for m in mcaplog.iter_messages(path) if m.topic != mcaplog.DROPS_TOPIC]
    assert [(m.topic, m.data, m.log_time, m.publish_time) for m in got] == expected

    by_topic = {m.topic: m for m in got}
    assert by_topic["facefind/sim/transitions/a0"].schema_name == "transition"
    assert by_topic["facefind/sim/transitions/a0"].message_encoding == "msgpack"
    assert by_topic["facefind/sim/stats/learner"].schema_name == "stats"
    assert by_topic["facefind/sim/junk"].schema_name == mcaplog.GENERIC_SCHEMA_NAME
    assert w.stats()["unknown"] == sum(t == "facefind/sim/junk" for t, *_ in expected)

    # mcap's own indexed reader agrees: schemas, counts, zstd chunks, finished summary.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            "transition": "jsonschema",
            "stats": "jsonschema",
            "bytes": "jsonschema",
            mcaplog.DROPS_SCHEMA_NAME: "jsonschema",
        }
        assert (
            json.loads(next(s for s in summary.schemas.values() if s.name == "transition").data)
            == (SCHEMAS["transition"])
        )
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        assert len(summary.chunk_indexes) > 1
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        indexed = [m.data for _, c, m in reader.iter_messages() if c.topic != mcaplog.DROPS_TOPIC]
    assert indexed == [p for _, p, _, _ in expected]

    s = mcaplog.summarize(path)
    assert s["finished"] and s["error"] is None
    assert s["counts"] == counts
    assert s["compression"] == ["zstd"]
    assert s["start_ns"] == expected[0][2]
    assert s["drops"] == {"total": 0, "by_topic": {}, "source": "metadata"}
    a0 = next(c for c in s["channels"] if c["topic"] == "facefind/sim/transitions/a0")
    assert a0["rate_hz"] == pytest.approx(1e9 / 3e6)  # one every 3 ms of log time


def test_iter_messages_filters_topics_and_time(tmp_path):
    w, expected = write_sample(tmp_path / "rec", n=90)
    start, end = expected[10][2], expected[40][2]
    got = list(mcaplog.iter_messages(w.paths[0], topics=["facefind/sim/transitions/a1"], start_ns=start, end_ns=end))
    want = [p for t, p, log_ns, _ in expected if t == "facefind/sim/transitions/a1" and start <= log_ns < end]
    assert [m.data for m in got] == want and want


# ------------------------------------------------------------------------------------------ kill safety

CHILD = textwrap.dedent(
    """
    import sys, msgpack
    from facefind_common.recording.mcaplog import McapLogWriter, McapLogConfig
    w = McapLogWriter(sys.argv[1], {"seq": {"type": "object"}}, McapLogConfig(flush_interval_s=0.2))
    i, reported = 0, 0
    while True:  # ends by SIGKILL from the test (or when the parent's pipe closes)
        if w.write("facefind/test/seq", msgpack.packb({"t": "seq", "v": 1, "ts": i, "i": i, "pad": b"x" * 500})):
            i += 1  # messages are numbered in acceptance order, so accepted = 0..i-1
        flushed = w.stats()["flushed"]
        if flushed != reported:
            reported = flushed
            print(flushed, flush=True)
    """
)


def test_sigkill_loses_only_messages_after_the_last_flush(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path / "killed")], stdout=subprocess.PIPE, env=env, cwd=REPO
    )
    flushed, flushes = 0, 0
    try:
        deadline = time.monotonic() + 30
        while flushes < 3 or flushed < 200:  # at least three flush points, and a few hundred messages
            assert time.monotonic() < deadline, "child did not report flushes in time"
            ready, _, _ = select.select([child.stdout], [], [], 1.0)
            if ready:
                line = child.stdout.readline()
                assert line, f"child exited early with {child.poll()}"
                flushed, flushes = int(line), flushes + 1
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
        child.stdout.close()

    path = tmp_path / "killed-0000.mcap"
    s = mcaplog.summarize(path)
    assert not s["finished"]
    got = list(mcaplog.iter_messages(path, topics=["facefind/test/seq"]))
    numbers = [msgpack.unpackb(m.data)["i"] for m in got]
    assert numbers == list(range(len(numbers)))  # a gap-free prefix, each byte intact
    assert len(numbers) >= flushed  # everything before the last flush the child saw survived
    assert all(
        m.data == msgpack.packb({"t": "seq", "v": 1, "ts": i, "i": i, "pad": b"x" * 500})
        for i, m in zip(numbers, got, strict=True)
    )

    recovered = tmp_path / "recovered.mcap"
    assert mcaplog.recover(path, recovered) == s["messages"]
    with open(recovered, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == s["messages"]


# ---------------------------------------------------------------------------------------------- rotation


def test_rotation_by_size(tmp_path):
    rng = np.random.default_rng(1)
    payloads = [wire("transition", i, obs=rng.bytes(10_000)) for i in range(100)]
    cfg = McapLogConfig(chunk_size=30_000, rotate_bytes=200_000, rotate_s=None)
    with McapLogWriter(tmp_path / "rot", SCHEMAS, cfg) as w:
        for p in payloads:
            assert w.write("facefind/sim/transitions/a0", p)
    assert [p.name for p in w.paths] == [f"rot-{i:04d}.mcap" for i in range(len(w.paths))]
    assert len(w.paths) >= 4  # ~1 MB of incompressible payload in 200 KB files
    got = []
    for path in w.paths:
        s = mcaplog.summarize(path)
        assert s["finished"]
        assert path.stat().st_size < 200_000 + 2 * 30_000  # overshoot at most about a chunk
        got += [m.data for m in mcaplog.iter_messages(path, topics=["facefind/sim/transitions/a0"])]
    assert got == payloads


def test_rotation_by_duration(tmp_path):
    cfg = McapLogConfig(rotate_s=0.05, rotate_bytes=None, flush_interval_s=0.01)
    written = 0
    with McapLogWriter(tmp_path / "dur", SCHEMAS, cfg) as w:
        deadline = time.monotonic() + 10
        while len(w.paths) < 3:  # each message written after 50 ms opens a new file
            assert time.monotonic() < deadline, "no rotation by duration"
            assert w.write("k", wire("stats", written))
            written += 1
            wait_until(lambda n=written: w.stats()["written"] == n, what="message written")
    counts = [mcaplog.summarize(p)["counts"].get("k", 0) for p in w.paths]
    assert all(mcaplog.summarize(p)["finished"] for p in w.paths)
    assert sum(counts) == written and all(c > 0 for c in counts)


def test_numbering_goes_on_and_never_overwrites(tmp_path):
    """A writer restarted on a prefix continues after the highest number there; the old (cut) file stays."""
    cut = tmp_path / "rec-0003.mcap"
    cut.write_bytes(_cut_file(tmp_path))
    before = cut.read_bytes()
    (tmp_path / "rec-0001.mcap").write_bytes(before)
    (tmp_path / "other-0009.mcap").write_bytes(before)  # another prefix: not ours
    with McapLogWriter(tmp_path / "rec", SCHEMAS) as w:
        assert w.next_index == 4
        assert w.write("k", wire("stats", 1))
    assert [p.name for p in w.paths] == ["rec-0004.mcap"]
    assert cut.read_bytes() == before and mcaplog.summarize(w.paths[0])["finished"]
    s = mcaplog.summarize(cut)
    assert not s["finished"] and s["messages"] > 0  # the cut file is still readable
    assert [i for i, _ in mcaplog.sequence_files(tmp_path / "rec")] == [1, 3, 4]


def _cut_file(tmp_path: Path) -> bytes:
    """The bytes of a file whose writer was killed: a finished file without its last third."""
    w, _ = write_sample(tmp_path / "src", n=60, chunk_size=2_000)
    data = w.paths[0].read_bytes()
    return data[: len(data) * 2 // 3]


def test_retention_deletes_the_oldest_finished_files_never_the_open_one(tmp_path):
    rng = np.random.default_rng(4)
    old = tmp_path / "ret-0000.mcap"  # a previous incarnation's file under the same prefix: counted, oldest
    old.write_bytes(_cut_file(tmp_path))
    cfg = McapLogConfig(chunk_size=20_000, rotate_bytes=100_000, rotate_s=None, max_total_bytes=300_000)
    sizes = []
    with McapLogWriter(tmp_path / "ret", SCHEMAS, cfg) as w:
        for i in range(120):  # ~1.2 MB of incompressible payload: a dozen files of 100 KB
            assert w.write("facefind/sim/transitions/a0", wire("transition", i, obs=rng.bytes(10_000)))
            wait_until(lambda n=i + 1: w.stats()["written"] == n, what="message written")
            on_disk = [p for _, p in mcaplog.sequence_files(tmp_path / "ret")]
            sizes.append(sum(p.stat().st_size for p in on_disk))
            assert w.paths[-1] in on_disk  # the open file is never deleted
    stats = w.stats()
    deleted = [p for p, _ in w.deleted]
    assert deleted[0] == old and stats["deleted_files"] == len(deleted) >= 8
    assert stats["deleted_bytes"] == sum(n for _, n in w.deleted)
    remaining = [p for _, p in mcaplog.sequence_files(tmp_path / "ret")]
    assert remaining == [p for p in w.paths if p not in deleted] and remaining[-1] == w.paths[-1]
    assert deleted == sorted(deleted)  # oldest first
    assert all(mcaplog.summarize(p)["finished"] for p in remaining)
    # Checked at each rotation: the total exceeds the budget by at most the file being written.
    assert max(sizes) <= 300_000 + 100_000 + 2 * 20_000
    assert (tmp_path / "src-0000.mcap").is_file()  # another prefix in the folder is not this writer's to delete


def test_retention_keeps_the_open_file_even_past_the_budget(tmp_path):
    cfg = McapLogConfig(rotate_bytes=None, rotate_s=None, max_total_bytes=1, retention_check_s=0.0,
                        flush_interval_s=0.01)
    with McapLogWriter(tmp_path / "one", SCHEMAS, cfg) as w:
        for i in range(20):
            assert w.write("k", wire("stats", i, pad=b"x" * 1000))
        wait_until(lambda: w.stats()["flushed"] == 20, what="flushed")  # the flush ran retention: one file
        assert w.paths[0].exists() and w.stats()["deleted_files"] == 0
    assert mcaplog.summarize(w.paths[0])["counts"]["k"] == 20


# ------------------------------------------------------------------------------------------------- drops


def test_overloaded_queue_drops_and_counts_per_topic(tmp_path):
    cfg = McapLogConfig(queue_max_messages=2)
    accepted = {"a": 0, "b": 0}
    n = 3000
    with McapLogWriter(tmp_path / "drop", SCHEMAS, cfg) as w:
        for i in range(n):
            topic = "a" if i % 2 else "b"
            accepted[topic] += w.write(topic, wire("stats", i, pad=b"p" * 100))
    stats = w.stats()
    dropped = {t: n // 2 - accepted[t] for t in accepted}
    assert stats["dropped"] == sum(dropped.values()) > 0  # 3000 puts in a burst overrun a 2-slot queue
    assert stats["drops_by_topic"] == {t: d for t, d in dropped.items() if d}

    s = mcaplog.summarize(w.paths[0])
    assert {t: s["counts"].get(t, 0) for t in accepted} == accepted
    assert s["drops"]["total"] == stats["dropped"] and s["drops"]["source"] == "metadata"
    assert s["drops"]["by_topic"] == stats["drops_by_topic"]
    last = [json.loads(m.data) for m in mcaplog.iter_messages(w.paths[0], topics=[mcaplog.DROPS_TOPIC])][-1]
    assert last == {"total": stats["dropped"], "by_topic": stats["drops_by_topic"]}


def test_byte_budget_and_closed_writer_drop(tmp_path):
    w = McapLogWriter(tmp_path / "budget", SCHEMAS, McapLogConfig(queue_max_bytes=1000))
    assert not w.write("big", wire("stats", 1, pad=b"x" * 2000))
    assert w.write("small", wire("stats", 2))
    w.close()
    assert not w.write("late", wire("stats", 3))
    assert w.stats()["drops_by_topic"] == {"big": 1, "late": 1}
    assert mcaplog.summarize(w.paths[0])["drops"]["by_topic"] == {"big": 1}  # "late" came after the file


def test_disk_errors_are_counted_not_raised(tmp_path):
    directory = tmp_path / "gone"
    w = McapLogWriter(directory / "rec", SCHEMAS)
    directory.rmdir()  # the file cannot be created: every write fails in the writer thread
    assert w.write("k", wire("stats", 1)) and w.write("k", wire("stats", 2))
    w.close()
    assert w.stats()["errors"] == 2 and w.stats()["written"] == 0 and not w.paths
    assert not w._thread.is_alive()


# ------------------------------------------------------------------------------------- Foxglove mirrors


@pytest.mark.parametrize("shape", [(48, 64), (48, 64, 3)])
def test_foxglove_image_validates_and_decodes(shape):
    frame = np.random.default_rng(2).integers(0, 256, shape, dtype=np.uint8)
    msg = json.loads(mcaplog.foxglove_compressed_image(frame, 12_345_678_901, "camera"))
    jsonschema.Draft202012Validator.check_schema(mcaplog.FOXGLOVE_COMPRESSED_IMAGE_SCHEMA)
    jsonschema.validate(msg, mcaplog.FOXGLOVE_COMPRESSED_IMAGE_SCHEMA)
    assert msg["timestamp"] == {"sec": 12, "nsec": 345_678_901} and msg["format"] == "png"
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(msg["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(decoded if frame.ndim == 2 else decoded[..., ::-1], frame)  # PNG is lossless, RGB kept
    jpeg = json.loads(mcaplog.foxglove_compressed_image(frame, 0, "c", "jpeg"))
    jsonschema.validate(jpeg, mcaplog.FOXGLOVE_COMPRESSED_IMAGE_SCHEMA)
    assert jpeg["format"] == "jpeg"
    data = base64.b64decode(jpeg["data"])
    assert data[:2] == b"\xff\xd8"  # a JPEG stream (SOI marker): what Foxglove's image panel decodes
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.shape == frame.shape
    with pytest.raises(ValueError):
        mcaplog.foxglove_compressed_image(frame.astype(np.float32), 0, "camera")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**msg, "format": "bmp"}, mcaplog.FOXGLOVE_COMPRESSED_IMAGE_SCHEMA)


def test_jpeg_mirror_of_a_smooth_frame_is_close_and_smaller_than_png():
    """Camera-like content (smooth, not noise): JPEG q90 is near-lossless to the eye and smaller."""
    y, x = np.mgrid[0:84, 0:84]
    frame = (128 + 60 * np.sin(x / 9.0) * np.cos(y / 13.0)).astype(np.uint8)
    sizes = {}
    for fmt in ("png", "jpeg"):
        msg = json.loads(mcaplog.foxglove_compressed_image(frame, 5, "state", fmt))
        sizes[fmt] = len(msg["data"])
        decoded = cv2.imdecode(np.frombuffer(base64.b64decode(msg["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
        assert np.abs(decoded.astype(int) - frame).mean() < (0.01 if fmt == "png" else 2.0)
    assert sizes["jpeg"] < sizes["png"]


def test_stats_json_for_plot_panel():
    data = json.loads(
        mcaplog.stats_json(
            {"loss": np.float32(0.5), "nan": float("nan"), "ok": True, "q": {"mean": 1, "max": np.int64(3)}}
        )
    )
    assert data == {"loss": 0.5, "nan": None, "ok": 1, "q": {"mean": 1, "max": 3}}
    jsonschema.validate(data, mcaplog.STATS_SCHEMA)
    with pytest.raises(ValueError, match="label"):
        mcaplog.stats_json({"label": "text"})


def test_mirror_event_and_stats_channels_in_file(tmp_path):
    frame = np.zeros((84, 84), np.uint8)
    with McapLogWriter(tmp_path / "fox", SCHEMAS) as w:
        assert w.write_image("facefind/sim/camera/a0/foxglove", frame, ts_ns=42, frame_id="a0")
        assert w.write_stats("facefind/sim/stats/learner/json", {"loss": 0.1})
        assert w.write_event("facefind/sim/liveliness", {"kind": "delete", "key": "facefind/sim/actor/a0"})
        with pytest.raises(TypeError):
            w.write_event("facefind/sim/liveliness", {"bad": object()})
    by_topic = {m.topic: m for m in mcaplog.iter_messages(w.paths[0])}
    with open(w.paths[0], "rb") as f:
        schemas = {s.name: s for s in make_reader(f).get_summary().schemas.values()}
    for topic, schema_name in [
        ("facefind/sim/camera/a0/foxglove", mcaplog.FOXGLOVE_COMPRESSED_IMAGE),
        ("facefind/sim/stats/learner/json", mcaplog.STATS_SCHEMA_NAME),
        ("facefind/sim/liveliness", mcaplog.EVENT_SCHEMA_NAME),
    ]:
        m = by_topic[topic]
        assert (m.schema_name, m.message_encoding) == (schema_name, "json")
        jsonschema.validate(json.loads(m.data), json.loads(schemas[schema_name].data))
    assert by_topic["facefind/sim/camera/a0/foxglove"].publish_time == 42


def test_protobuf_messages_keep_their_schema_beside_a_json_one_of_the_same_name(tmp_path):
    """write_protobuf: schema encoding "protobuf" with the FileDescriptorSet as given, message encoding
    "protobuf", bytes as given; a JSON schema of the same name (the older image mirror) stays a separate record,
    and recover() keeps both."""
    from foxglove.messages import CompressedImage, Timestamp

    from facefind_common.recording.foxglove_mirror import protobuf_schema

    name, descriptor = protobuf_schema(CompressedImage)
    assert name == mcaplog.FOXGLOVE_COMPRESSED_IMAGE and descriptor == CompressedImage.get_schema().data
    data = [CompressedImage(timestamp=Timestamp(sec=1, nsec=i), frame_id="a0", data=bytes([i]) * 9, format="jpeg")
            .encode() for i in range(3)]
    with McapLogWriter(tmp_path / "pb", SCHEMAS) as w:
        for i, d in enumerate(data):
            assert w.write_protobuf("facefind/sim/transitions/a0/image", d, name, descriptor, publish_ns=i,
                                    recv_ns=100 + i)
        assert w.write_image("facefind/sim/camera/a0/foxglove", np.zeros((8, 8), np.uint8), ts_ns=5, frame_id="a0")
        with pytest.raises(ValueError, match="FileDescriptorSet"):
            w.write_protobuf("x", b"", name, b"")
    fixed = tmp_path / "fixed.mcap"
    assert mcaplog.recover(w.paths[0], fixed) == 5  # and the drops record
    for path in (w.paths[0], fixed):
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        schemas = sorted((s.name, s.encoding) for s in summary.schemas.values() if s.name == name)
        assert schemas == [(name, "jsonschema"), (name, "protobuf")]
        channels = {c.topic: (summary.schemas[c.schema_id].encoding, c.message_encoding)
                    for c in summary.channels.values()}
        assert channels["facefind/sim/transitions/a0/image"] == ("protobuf", "protobuf")
        assert channels["facefind/sim/camera/a0/foxglove"] == ("jsonschema", "json")
        pb = [s for s in summary.schemas.values() if s.encoding == "protobuf"]
        assert pb[0].data == descriptor
        got = list(mcaplog.iter_messages(path, topics="facefind/sim/transitions/a0/image"))
        assert [(m.data, m.publish_time, m.log_time, m.message_encoding) for m in got] == [
            (d, i, 100 + i, "protobuf") for i, d in enumerate(data)]


def test_mirrors_switched_off(tmp_path):
    with McapLogWriter(tmp_path / "off", SCHEMAS, McapLogConfig(foxglove_mirrors=False)) as w:
        assert not w.write_image("cam", np.zeros((8, 8), np.uint8), 0, "cam")
        assert w.write("k", wire("stats", 1))
    assert "cam" not in mcaplog.summarize(w.paths[0])["counts"]
    assert w.stats()["dropped"] == 0


# ------------------------------------------------------------------------------------ truncated files


def test_summarize_and_recover_truncated_files(tmp_path):
    w, expected = write_sample(tmp_path / "full", n=240, chunk_size=8_000)
    full = w.paths[0].read_bytes()
    with open(w.paths[0], "rb") as f:
        chunk_indexes = make_reader(f).get_summary().chunk_indexes
    assert len(chunk_indexes) >= 5
    all_msgs = list(mcaplog.iter_messages(w.paths[0]))
    for cut in [
        0,
        5,
        8,
        30,
        *(c.chunk_start_offset + c.chunk_length // 2 for c in chunk_indexes),
        *(c.chunk_start_offset + c.chunk_length for c in chunk_indexes),
        len(full) - 9,
    ]:
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(full[:cut])
        # Expected: exactly the messages of the chunks that lie wholly before the cut (log times are unique
        # and increasing, so a chunk's messages are those within its time range).
        whole = [c for c in chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
        last_ns = max((c.message_end_time for c in whole), default=-1)
        want = [m for m in all_msgs if m.log_time <= last_ns]

        s = mcaplog.summarize(path)
        assert not s["finished"]
        assert s["messages"] == len(want), cut
        assert list(mcaplog.iter_messages(path)) == want
        if want:
            assert s["end_ns"] == want[-1].log_time

        fixed = tmp_path / f"fixed{cut}.mcap"
        assert mcaplog.recover(path, fixed) == len(want)
        with open(fixed, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary().statistics.message_count == len(want)
            assert [m.data for _, _, m in reader.iter_messages(log_time_order=False)] == [m.data for m in want]
        assert mcaplog.summarize(fixed)["finished"]


def test_summarize_rejects_a_non_mcap_file(tmp_path):
    path = tmp_path / "x.mcap"
    for data in [b"not an mcap file at all", b"abc"]:
        path.write_bytes(data)
        with pytest.raises(ValueError, match="not an MCAP file"):
            mcaplog.summarize(path)


def test_corrupt_chunk_stops_reading_without_crashing(tmp_path):
    w, expected = write_sample(tmp_path / "full", n=120, chunk_size=8_000)
    data = bytearray(w.paths[0].read_bytes())
    with open(w.paths[0], "rb") as f:
        chunk_indexes = make_reader(f).get_summary().chunk_indexes
    second = chunk_indexes[1]
    data[second.chunk_start_offset + second.chunk_length - 10] ^= 0xFF  # inside the compressed records
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    s = mcaplog.summarize(path)
    assert not s["finished"] and s["error"]
    first_end = chunk_indexes[0].message_end_time
    assert s["messages"] == sum(1 for _, _, log_ns, _ in expected if log_ns <= first_end)
