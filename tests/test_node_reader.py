"""An independent reader (Foxglove's TypeScript SDK, tests/node/read_counts.mjs) sees the same messages as ours.

Needs node and `npm ci --prefix tests/node --ignore-scripts` (CI runs it); skipped with the reason otherwise.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import msgpack
import numpy as np
import pytest

from facefind_common.recording import foxglove_mirror, mcaplog
from facefind_common.recording.mcaplog import McapLogConfig, McapLogWriter
from facefind_common.transport import wire

NODE_DIR = Path(__file__).resolve().parent / "node"
NODE = shutil.which("node")

pytestmark = [
    pytest.mark.skipif(NODE is None, reason="node is not installed"),
    pytest.mark.skipif(
        not (NODE_DIR / "node_modules" / "@mcap" / "core").is_dir(),
        reason="tests/node/node_modules missing: run `npm ci --prefix tests/node --ignore-scripts`",
    ),
]


def node_counts(path: Path, stream: bool = False) -> dict:
    args = [NODE, str(NODE_DIR / "read_counts.mjs"), *(["--stream"] if stream else []), str(path)]
    done = subprocess.run(args, capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture
def recorded(tmp_path) -> Path:
    """A finished, multi-chunk file: msgpack channels, garbage, Foxglove image/stats/event mirrors (JSON and
    protobuf), drops."""
    schemas = {"transition": {"type": "object"}, "stats": {"type": "object"}}
    rng = np.random.default_rng(3)
    with McapLogWriter(tmp_path / "rec", schemas, McapLogConfig(chunk_size=20_000)) as w:
        for i in range(200):
            key = f"facefind/sim/transitions/a{i % 2}"
            assert w.write(key, msgpack.packb({"t": "transition", "v": 1, "ts": i, "obs": rng.bytes(3000)}))
            if i % 10 == 0:
                assert w.write("facefind/sim/stats/learner", msgpack.packb({"t": "stats", "v": 1, "ts": i}))
                assert w.write_image(
                    "facefind/sim/camera/a0/foxglove",
                    rng.integers(0, 255, (84, 84, 3), np.uint8),
                    ts_ns=i,
                    frame_id="a0",
                )
                assert w.write_stats("facefind/sim/stats/learner/json", {"loss": 1.0 / (i + 1)})
        assert w.write("facefind/sim/junk", b"\xc1 not msgpack")
        header = {"version": 3, "run": "r", "arch": "a", "dtype": "float32", "epsilon": None, "ts": 1,
                  "sha256": "0" * 64, "tensor_bytes": 0, "payload_bytes": 0, "tensors_recorded": False}
        assert w.write_json("facefind/sim/weights/header", json.dumps(header).encode(),
                            mcaplog.WEIGHTS_HEADER_SCHEMA_NAME)  # the recorder's slimmed weights
        assert w.write_image("facefind/sim/transitions/a0/image", rng.integers(0, 255, (84, 84), np.uint8),
                             ts_ns=1, frame_id="a0", fmt="jpeg")  # the recorder's mirrors
        assert w.write_event("facefind/sim/liveliness", {"kind": "put", "key": "facefind/sim/actor/a0"})
        # the recorder's typed mirrors (the live view's topics): protobuf CompressedImage and ImageAnnotations
        msg = wire.Transitions(
            rig="ptz", actor="a1", episode=2, frames=rng.integers(0, 255, (2, 84, 84), np.uint8),
            actions=np.array([5], np.uint8), rewards=np.array([-0.05], np.float32), terminated=np.zeros(1, bool),
            truncated=np.zeros(1, bool), weights_version=np.zeros(1, np.int64),
            faces=np.array([[0.3, 0.3, 0.2, 0.2]] * 2, np.float32))
        ts = foxglove_mirror.timestamp(7_000_000_123)
        for topic, message in ((foxglove_mirror.image_topic("ptz", "a1"), foxglove_mirror.compressed_image(msg, 0, ts)),
                               (foxglove_mirror.annotations_topic("ptz", "a1"),
                                foxglove_mirror.annotations("ptz", msg, 0, ts))):
            assert w.write_protobuf(topic, message.encode(), *foxglove_mirror.protobuf_schema(type(message)))
    [path] = w.paths
    return path


def test_node_indexed_reader_matches_python(recorded):
    ours = mcaplog.summarize(recorded)
    assert ours["finished"] and ours["chunks"] > 1
    theirs = node_counts(recorded)
    assert theirs["counts"] == ours["counts"]
    assert theirs["schemas"]["facefind/sim/camera/a0/foxglove"] == mcaplog.FOXGLOVE_COMPRESSED_IMAGE
    assert theirs["schemas"]["facefind/sim/transitions/a0"] == "transition"
    assert theirs["schemas"]["facefind/sim/weights/header"] == mcaplog.WEIGHTS_HEADER_SCHEMA_NAME
    assert theirs["schemas"]["facefind/sim/transitions/a0/image"] == mcaplog.FOXGLOVE_COMPRESSED_IMAGE
    assert node_counts(recorded, stream=True) == theirs | {"reader": "stream"}

    # protobuf channels: decoded from the file's own FileDescriptorSet by protobufjs
    image, notes = "facefind/ptz/transitions/a1/image", "facefind/ptz/transitions/a1/annotations"
    assert theirs["encodings"][image] == theirs["encodings"][notes] == ["protobuf", "protobuf"]
    assert theirs["encodings"]["facefind/sim/transitions/a0/image"] == ["jsonschema", "json"]
    assert (theirs["schemas"][image], theirs["schemas"][notes]) == ("foxglove.CompressedImage",
                                                                    "foxglove.ImageAnnotations")
    assert set(theirs["decoded"]) == {image, notes}
    img = theirs["decoded"][image]
    assert (img["format"], img["frame_id"], img["data"]["magic"]) == ("jpeg", "a1/episode-2/step-0", "ffd8ff")
    assert img["timestamp"] == {"seconds": 7, "nanos": 123}  # google.protobuf.Timestamp
    ann = theirs["decoded"][notes]
    assert len(ann["circles"]) == 1 and len(ann["points"]) == 2 and len(ann["texts"]) == 2  # cross and face box
    assert ann["texts"][0]["text"].startswith("a6: ")  # the action taken, Table 1's row


def test_node_reads_truncated_and_recovered_files(recorded, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[: recorded.stat().st_size * 2 // 3])
    ours = mcaplog.summarize(cut)
    assert not ours["finished"] and ours["messages"] > 0
    theirs = node_counts(cut, stream=True)
    assert (theirs["finished"], theirs["counts"]) == (False, ours["counts"])

    fixed = tmp_path / "fixed.mcap"
    assert mcaplog.recover(cut, fixed) == ours["messages"]
    assert node_counts(fixed)["counts"] == ours["counts"]  # the indexed reader accepts the recovered file
