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

from facefind_common import mcaplog
from facefind_common.mcaplog import McapLogConfig, McapLogWriter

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
    """A finished, multi-chunk file: msgpack channels, garbage, Foxglove image/stats/event mirrors, drops."""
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
