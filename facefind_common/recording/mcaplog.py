"""MCAP logging: a crash-safe recorder of bus traffic, and readers that survive truncated files.

Writer (`McapLogWriter`): one MCAP channel per key expression (topic = key expr), payloads stored exactly as
received (message encoding "msgpack"), one `jsonschema` schema per wire message type, zstd chunks. A writer
thread drains a bounded queue, so a slow disk never pushes back on the bus: when the queue is full the message
is dropped and counted per topic, and the counts go into the file (channel `facefind/recorder/drops` and the
`facefind.drops` metadata record). Every `flush_interval_s` the open chunk is closed and the file flushed, so
a SIGKILL loses at most that much. Files rotate by size and by duration: `<prefix>-0000.mcap`, `-0001`, ...;
a writer started on a prefix that already has files goes on after the highest number (a cut file is never
overwritten), and with `max_total_bytes` it deletes the prefix's oldest finished files, never the open one.

A payload that is not a msgpack map whose "t" names one of the given schemas is still recorded, on a channel
of schema "bytes" and message encoding "application/octet-stream" (channels are per (topic, schema), so such a
topic may have two). Camera frames, stats and events can be mirrored as JSON for Foxglove (write_image,
write_stats, write_event); the recorder's weights headers are JSON too (WEIGHTS_HEADER_SCHEMA). Typed Foxglove
messages (the recorder's image and annotation mirrors) go in as protobuf (write_protobuf: schema encoding
"protobuf", schema data the serialized FileDescriptorSet, message encoding "protobuf").

Readers (`summarize`, `iter_messages`, `recover`) walk the file front to back with mcap's StreamReader and
stop cleanly at the first incomplete record, so they work on files whose writer was killed.

Times are nanoseconds since the Unix epoch: log_time = receive time, publish_time = the message's "ts".
"""

from __future__ import annotations

import base64
import glob
import hashlib
import io
import json
import logging
import math
import os
import re
import threading
import time
from collections import defaultdict, deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import msgpack
import numpy as np
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from facefind_common.recording import budget

log = logging.getLogger(__name__)

LIBRARY = "facefind-mcaplog"
DROPS_TOPIC = "facefind/recorder/drops"
DROPS_METADATA = "facefind.drops"
GENERIC_SCHEMA_NAME = "bytes"  # payloads that are not a wire message of a known type
GENERIC_ENCODING = "application/octet-stream"


def _json_schema(schema: Mapping[str, Any]) -> bytes:
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


GENERIC_SCHEMA = _json_schema(
    {
        "title": GENERIC_SCHEMA_NAME,
        "description": "Payload that is not a facefind wire message of a known type, stored as received.",
    }
)

# Foxglove's foxglove.CompressedImage (JSON flavour: bytes travel as base64 strings).
FOXGLOVE_COMPRESSED_IMAGE = "foxglove.CompressedImage"
FOXGLOVE_COMPRESSED_IMAGE_SCHEMA: dict[str, Any] = {
    "title": FOXGLOVE_COMPRESSED_IMAGE,
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
            "required": ["sec", "nsec"],
            "description": "Timestamp of image",
        },
        "frame_id": {"type": "string", "description": "Frame of reference for the image"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
        "format": {"type": "string", "enum": ["png", "jpeg"], "description": "Image format"},
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}

# Scalars for Foxglove's plot panel: an object of numbers (null for non-finite), nested objects allowed.
STATS_SCHEMA_NAME = "facefind.Stats"
STATS_SCHEMA: dict[str, Any] = {
    "title": STATS_SCHEMA_NAME,
    "description": "Scalar statistics; non-finite values are null",
    "type": "object",
    "properties": {},  # Foxglove Studio 1.x drops a JSON channel whose schema has no properties
    "additionalProperties": {"anyOf": [{"type": "number"}, {"type": "null"}, {"$ref": "#"}]},
}

EVENT_SCHEMA_NAME = "facefind.Event"
EVENT_SCHEMA: dict[str, Any] = {
    "title": EVENT_SCHEMA_NAME,
    "description": "A discrete event, e.g. a Zenoh liveliness token appearing or going away",
    "type": "object",
    "properties": {},
}

DROPS_SCHEMA_NAME = "facefind.RecorderDrops"
DROPS_SCHEMA: dict[str, Any] = {
    "title": DROPS_SCHEMA_NAME,
    "description": "Messages the recorder dropped (queue full) since the previous file ended (first file: since start)",
    "type": "object",
    "properties": {
        "total": {"type": "integer", "minimum": 0},
        "by_topic": {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}},
    },
    "required": ["total", "by_topic"],
}

# The header of a weights message whose tensors the recorder did not keep (and, for a complete list of the
# versions that went out, of every other one too): see services/recorder (weights slimming).
WEIGHTS_HEADER_SCHEMA_NAME = "facefind.WeightsHeader"
WEIGHTS_HEADER_SCHEMA: dict[str, Any] = {
    "title": WEIGHTS_HEADER_SCHEMA_NAME,
    "description": "The header of one Weights message on the bus; tensors_recorded: its full bytes are in the "
                   "recording too (on the weights key itself)",
    "type": "object",
    "properties": {
        "version": {"type": "integer"},
        "run": {"type": "string"},
        "arch": {"type": "string"},
        "dtype": {"type": "string"},
        "epsilon": {"anyOf": [{"type": "number"}, {"type": "null"}]},
        "ts": {"type": "integer", "description": "sent, ns since epoch"},
        "sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$", "description": "SHA-256 of the tensors bytes"},
        "tensor_bytes": {"type": "integer", "minimum": 0},
        "payload_bytes": {"type": "integer", "minimum": 0},
        "tensors_recorded": {"type": "boolean"},
    },
    "required": ["version", "run", "arch", "dtype", "epsilon", "ts", "sha256", "tensor_bytes", "payload_bytes",
                 "tensors_recorded"],
}

# One step of an actor or the bridge, beside its image mirror (facefind_common/recording/foxglove_mirror.step_record).
STEP_SCHEMA_NAME = "facefind.LiveStep"
STEP_SCHEMA: dict[str, Any] = {"title": STEP_SCHEMA_NAME, "type": "object", "properties": {},
                               "description": "one step of an actor or the bridge"}

# Frame store (FrameStore, below): each distinct Transitions frame once per file, on FRAMES_TOPIC; the segment
# itself as a TRANSITIONS_REF record that names its frames. Readers (Scan) give back the original bytes.
FRAMES_TOPIC = "facefind/recorder/frames"
FRAME_SCHEMA_NAME = "facefind.Frame"
FRAME_ENCODING = "application/x-facefind-frame"
TRANSITIONS_REF_SCHEMA_NAME = "facefind.TransitionsRef"
TRANSITIONS_REF_ENCODING = "application/x-facefind-transitions-ref"
ORIGINAL_CHANNEL = "facefind.original_channel"  # a ref channel's metadata: the id of the channel it stands for
FRAME_SCHEMA: dict[str, Any] = {
    "title": FRAME_SCHEMA_NAME, "type": "object",
    "description": "One distinct Transitions frame of this file: a 4-byte little-endian id, then the frame's bytes",
}
TRANSITIONS_REF_SCHEMA: dict[str, Any] = {
    "title": TRANSITIONS_REF_SCHEMA_NAME, "type": "object",
    "description": "A Transitions message whose frames are in the file's frame store: msgpack [1, head, tail, "
                   "frame_bytes, ids] where head + the frames named by ids (uint32 LE) + tail are the message's "
                   "bytes as received; the channel's metadata facefind.original_channel names its msgpack channel",
}

_BUILTIN_JSON_SCHEMAS = {
    FRAME_SCHEMA_NAME: _json_schema(FRAME_SCHEMA),
    TRANSITIONS_REF_SCHEMA_NAME: _json_schema(TRANSITIONS_REF_SCHEMA),
    STEP_SCHEMA_NAME: _json_schema(STEP_SCHEMA),
    FOXGLOVE_COMPRESSED_IMAGE: _json_schema(FOXGLOVE_COMPRESSED_IMAGE_SCHEMA),
    WEIGHTS_HEADER_SCHEMA_NAME: _json_schema(WEIGHTS_HEADER_SCHEMA),
    STATS_SCHEMA_NAME: _json_schema(STATS_SCHEMA),
    EVENT_SCHEMA_NAME: _json_schema(EVENT_SCHEMA),
    DROPS_SCHEMA_NAME: _json_schema(DROPS_SCHEMA),
}


# --------------------------------------------------------------------------------------------- payloads


def peek_type_and_ts(payload: bytes) -> tuple[str | None, int | None]:
    """The "t" (type) and "ts" (sent time, ns) of a msgpack map without decoding the rest.

    Other values are skipped, not built, and reading stops once both are found, so a 150 KB transition
    costs the same few microseconds as a 200-byte one. Anything that is not such a map gives (None, None);
    a missing or ill-typed field gives None for that field. Never raises on bad bytes.
    """
    msg_type: str | None = None
    ts: int | None = None
    try:
        # A file-like source with a small read size: the bulk of the payload is never copied.
        unpacker = msgpack.Unpacker(io.BytesIO(payload), raw=False, read_size=256, max_buffer_size=1 << 31)
        n_keys = unpacker.read_map_header()
        seen_t = seen_ts = False
        for _ in range(n_keys):
            key = unpacker.unpack()
            if key == "t" and not seen_t:
                value = unpacker.unpack()
                seen_t = True
                msg_type = value if isinstance(value, str) and value else None
            elif key == "ts" and not seen_ts:
                value = unpacker.unpack()
                seen_ts = True
                ok = isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 1 << 64
                ts = value if ok else None
            else:
                unpacker.skip()
            if seen_t and seen_ts:
                break
    except (ValueError, msgpack.UnpackException, UnicodeDecodeError, TypeError):
        # Garbage on the wire (ValueError covers msgpack's FormatError/StackError and "not a map").
        return None, None
    return msg_type, ts


JPEG_QUALITY = 90


def foxglove_compressed_image(frame: np.ndarray, ts_ns: int, frame_id: str, fmt: str = "png",
                              quality: int = JPEG_QUALITY) -> bytes:
    """A foxglove.CompressedImage (JSON) of a uint8 frame: HxW (mono) or HxWx3 (RGB); `quality` for JPEG."""
    import cv2  # only the image mirror needs OpenCV

    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3)):
        raise ValueError(f"expected a uint8 HxW or HxWx3 frame, got {frame.dtype} {frame.shape}")
    if fmt not in ("png", "jpeg"):
        raise ValueError(f"format must be 'png' or 'jpeg', got {fmt!r}")
    if ts_ns < 0:
        raise ValueError(f"ts_ns must be >= 0, got {ts_ns}")
    bgr = frame if frame.ndim == 2 else np.ascontiguousarray(frame[..., ::-1])  # OpenCV encodes BGR
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpeg" else []
    ok, encoded = cv2.imencode(".png" if fmt == "png" else ".jpg", bgr, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {frame.shape} frame as {fmt}")
    message = {
        "timestamp": {"sec": ts_ns // 1_000_000_000, "nsec": ts_ns % 1_000_000_000},
        "frame_id": frame_id,
        "data": base64.b64encode(encoded.tobytes()).decode("ascii"),
        "format": fmt,
    }
    return json.dumps(message, separators=(",", ":")).encode()


def _plot_value(key: str, value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plot_value(f"{key}.{k}", v) for k, v in value.items()}
    if isinstance(value, bool | np.bool_):
        return int(value)
    if isinstance(value, int | float | np.integer | np.floating):
        value = value.item() if isinstance(value, np.generic) else value
        return value if math.isfinite(value) else None  # JSON has no NaN/inf
    raise ValueError(f"stats value {key!r} must be a number or a dict of numbers, got {type(value).__name__}")


def stats_json(stats: Mapping[str, Any]) -> bytes:
    """JSON bytes of scalar stats for Foxglove's plot panel (schema STATS_SCHEMA). Bools become 0/1,
    NaN/inf become null; anything that is not a number (or a dict of numbers) raises ValueError."""
    return json.dumps({str(k): _plot_value(str(k), v) for k, v in stats.items()}, separators=(",", ":")).encode()


# ------------------------------------------------------------------------------------------------ writer


# Frames a file's store names at once (writer and readers agree on it: a frame whose id is older than the newest
# id minus this is stored again). 8192 frames of 84x84: 58 MB for a reader to hold; the default ptz capture has
# 1196 poses a person.
FRAME_STORE_FRAMES = 8192
_FRAME_ID = np.dtype("<u4")


def frames_span(payload: bytes) -> tuple[int, int, int] | None:
    """(start, end, frame_bytes) of a Transitions message's frames data within `payload`: a uint8 array of
    shape [n, h, w], the bytes of frame i at start + i * frame_bytes. None when the payload is not such a
    message (then it is recorded as received). Never raises on bad bytes."""
    try:
        unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(payload) + 16)
        unpacker.feed(payload)
        for _ in range(unpacker.read_map_header()):
            key = unpacker.unpack()
            if key != "frames":
                unpacker.skip()
                continue
            dtype = shape = span = None
            for _ in range(unpacker.read_map_header()):
                name = unpacker.unpack()
                if name == "data":
                    data = unpacker.unpack()
                    end = unpacker.tell()
                    span = (end - len(data), end) if isinstance(data, bytes) else None
                elif name in ("dtype", "shape"):
                    value = unpacker.unpack()
                    dtype, shape = (value, shape) if name == "dtype" else (dtype, value)
                else:
                    unpacker.skip()
            ok = (dtype == "uint8" and span is not None and isinstance(shape, list) and len(shape) == 3
                  and all(type(d) is int and d > 0 for d in shape) and math.prod(shape) == span[1] - span[0])
            return (span[0], span[1], shape[1] * shape[2]) if ok else None
    except (ValueError, msgpack.UnpackException, UnicodeDecodeError, TypeError):
        return None
    return None


class FrameStore:
    """The writer's side of a file's frame store: which frames the file holds (by BLAKE2b digest) under which
    id. `slim(payload)` -> (new frame records, the TransitionsRef record) or None (record as received)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.ids: dict[bytes, int] = {}
        self.next_id = 0
        self.stored = 0  # frames written to the store
        self.reused = 0  # frames a segment named instead of carrying them

    def slim(self, payload: bytes) -> tuple[list[bytes], bytes] | None:
        span = frames_span(payload)
        if span is None:
            return None
        start, end, size = span
        view = memoryview(payload)
        new, ids = [], np.empty((end - start) // size, _FRAME_ID)
        for i, at in enumerate(range(start, end, size)):
            frame = view[at:at + size]
            digest = hashlib.blake2b(frame, digest_size=16).digest()
            known = self.ids.get(digest)
            if known is None or known < self.next_id - self.capacity:
                known = self.ids[digest] = self.next_id
                self.next_id += 1
                new.append(np.array([known], _FRAME_ID).tobytes() + bytes(frame))
                self.stored += 1
            else:
                self.reused += 1
            ids[i] = known
        if len(self.ids) > 2 * self.capacity:  # forget what no reader holds any more
            self.ids = {d: i for d, i in self.ids.items() if i >= self.next_id - self.capacity}
        ref = msgpack.packb([1, bytes(view[:start]), bytes(view[end:]), size, ids.tobytes()], use_bin_type=True)
        return new, ref


class FrameBook:
    """The readers' side: the frames of one file seen so far (the newest `capacity` ids)."""

    def __init__(self, capacity: int = FRAME_STORE_FRAMES):
        self.capacity = capacity
        self.frames: dict[int, bytes] = {}

    def add(self, record: bytes) -> None:
        if len(record) < 4:
            raise ValueError("frame record shorter than its id")
        frame_id = int(np.frombuffer(record[:4], _FRAME_ID)[0])
        self.frames[frame_id] = bytes(record[4:])
        self.frames.pop(frame_id - self.capacity, None)

    def expand(self, ref: bytes) -> bytes:
        """The original message bytes of a TransitionsRef record; ValueError if a frame is not in the book."""
        version, head, tail, size, ids = msgpack.unpackb(ref, raw=False)
        if version != 1:
            raise ValueError(f"TransitionsRef version {version}")
        try:
            frames = [self.frames[int(i)] for i in np.frombuffer(ids, _FRAME_ID)]
        except KeyError as e:
            raise ValueError(f"frame {e} is not in this file's store") from None
        if any(len(f) != size for f in frames):
            raise ValueError("a stored frame has the wrong size")
        return b"".join([head, *frames, tail])


@dataclass(frozen=True)
class McapLogConfig:
    chunk_size: int = 4 << 20  # uncompressed bytes; a chunk also ends at every flush
    flush_interval_s: float = 1.0  # crash safety: a SIGKILL loses at most about this much
    rotate_bytes: int | None = 1 << 30  # start a new file past this size (None: never); may overshoot 1 chunk
    rotate_s: float | None = 3600.0  # ... or after this long (None: never)
    queue_max_messages: int = 10_000  # bounded queue: past either limit a message is dropped and counted
    queue_max_bytes: int = 512 << 20
    foxglove_mirrors: bool = True  # write_image() records foxglove.CompressedImage mirrors
    fsync: bool = False  # fsync at each flush: also survive power loss, at the cost of disk latency
    # Retention: past this many bytes in the prefix's files, the oldest finished ones are deleted (never the
    # open one), at each rotation and every `retention_check_s`. None: keep everything.
    max_total_bytes: int | None = None
    retention_check_s: float = 5.0
    # Lossless: every distinct Transitions frame once per file (FrameStore). 0: record segments as received.
    frame_store: int = FRAME_STORE_FRAMES


class _Item(NamedTuple):
    topic: str
    payload: bytes
    log_ns: int
    publish_ns: int | None  # None: take "ts" from the payload (wire messages)
    schema_name: str | None  # None: a wire message, type peeked from the payload
    encoding: str
    schema_data: bytes | None = None  # a protobuf schema's FileDescriptorSet (None: a built-in JSON schema)


_STOP = object()


class McapLogWriter:
    """Records bus messages to MCAP files `<path_prefix>-NNNN.mcap` without ever blocking the caller.

    Numbering goes on from the highest NNNN already in the folder, so a writer restarted on the same prefix
    never overwrites a file (a cut one stays as it is, readable by `Scan`). `schemas` maps a wire message
    type ("t") to its JSON Schema (dict, str or bytes), e.g. wire.SCHEMAS.
    All write methods are thread-safe, return True when the message was queued and False when it was dropped
    (queue full, or the writer closed); they never raise on bad payload bytes.
    """

    def __init__(
        self,
        path_prefix: str | os.PathLike[str],
        schemas: Mapping[str, Mapping[str, Any] | str | bytes],
        config: McapLogConfig | None = None,
    ) -> None:
        if not hasattr(Writer, "flush"):  # Writer.flush() ends the open chunk; older mcap has no public way
            raise RuntimeError("McapLogWriter needs mcap >= 1.6 (Writer.flush)")
        self.config = config or McapLogConfig()
        self._prefix = Path(path_prefix)
        self._prefix.parent.mkdir(parents=True, exist_ok=True)
        self._schemas = {name: _schema_data(s) for name, s in schemas.items()}
        self._queue: deque[_Item | object] = deque()
        self._backlog_bytes = 0  # payload bytes accepted, not yet written (guarded by _cond)
        self._cond = threading.Condition()
        self._closed = False
        self._drops: dict[str, int] = defaultdict(int)  # per topic, since start; guarded by _cond
        self._paths: list[Path] = []
        self._accepted = 0  # messages queued, all files (guarded by _cond)
        self._processed = 0  # of those, how many the writer thread has written or lost to errors (_cond)
        self._written = 0  # messages handed to the MCAP writer, all files
        self._flushed = 0  # of those, how many are on disk (flushed to the OS)
        self._unknown = 0  # payloads recorded on a generic "bytes" channel
        self._frames_stored = 0  # Transitions frames written to a file's frame store
        self._frames_reused = 0  # ... and those a segment named instead of carrying again
        self._errors = 0
        self._writer_cpu_s = 0.0  # set when the thread ends; stats() reads the live clock before
        self._file: _OpenFile | None = None
        self._drops_at_last_finish: dict[str, int] = {}  # a file counts the drops since the previous one ended
        self._next_index = max((i for i, _ in sequence_files(self._prefix)), default=-1) + 1
        self._bytes_finished = 0  # sizes of the files this writer finished
        self._bytes_open = 0  # the open file's size at its last flush
        self._deleted: list[tuple[Path, int]] = []  # retention: (file, bytes), oldest first
        self._next_retention = 0.0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    # -- producer side (any thread)

    def write(self, key_expr: str, payload: bytes, recv_ns: int | None = None) -> bool:
        """Record a wire message (msgpack bytes) received on `key_expr` at `recv_ns` (default: now)."""
        recv_ns = time.time_ns() if recv_ns is None else recv_ns
        return self._put(_Item(key_expr, bytes(payload), recv_ns, None, None, "msgpack"))

    def write_json(
        self, topic: str, data: bytes, schema_name: str, publish_ns: int | None = None, recv_ns: int | None = None
    ) -> bool:
        """Record JSON bytes on `topic` under a built-in schema (FOXGLOVE_COMPRESSED_IMAGE, STATS_SCHEMA_NAME,
        EVENT_SCHEMA_NAME)."""
        if schema_name not in _BUILTIN_JSON_SCHEMAS:
            raise ValueError(f"unknown JSON schema {schema_name!r}; expected one of {sorted(_BUILTIN_JSON_SCHEMAS)}")
        recv_ns = time.time_ns() if recv_ns is None else recv_ns
        publish_ns = recv_ns if publish_ns is None else publish_ns
        return self._put(_Item(topic, bytes(data), recv_ns, publish_ns, schema_name, "json"))

    def write_protobuf(
        self,
        topic: str,
        data: bytes,
        schema_name: str,
        schema_data: bytes,
        publish_ns: int | None = None,
        recv_ns: int | None = None,
    ) -> bool:
        """Record a protobuf message (`data`, already serialized) of type `schema_name`, whose serialized
        FileDescriptorSet is `schema_data` (for a Foxglove type: facefind_common.recording.foxglove_mirror
        .protobuf_schema). A topic's schema is registered once per file (the first one given wins)."""
        if not schema_name or not schema_data:
            raise ValueError("write_protobuf needs a schema name and its FileDescriptorSet bytes")
        recv_ns = time.time_ns() if recv_ns is None else recv_ns
        publish_ns = recv_ns if publish_ns is None else publish_ns
        return self._put(_Item(topic, bytes(data), recv_ns, publish_ns, schema_name, "protobuf", bytes(schema_data)))

    def write_event(self, topic: str, event: Mapping[str, Any], recv_ns: int | None = None) -> bool:
        """Record an event (e.g. liveliness put/delete) as JSON. A non-JSON-serialisable event raises TypeError."""
        return self.write_json(
            topic, json.dumps(dict(event), separators=(",", ":")).encode(), EVENT_SCHEMA_NAME, recv_ns=recv_ns
        )

    def write_stats(self, topic: str, stats: Mapping[str, Any], recv_ns: int | None = None) -> bool:
        """Record scalar stats as JSON for Foxglove's plot panel (see stats_json)."""
        return self.write_json(topic, stats_json(stats), STATS_SCHEMA_NAME, recv_ns=recv_ns)

    def write_image(
        self,
        topic: str,
        frame: np.ndarray,
        ts_ns: int,
        frame_id: str,
        fmt: str = "png",
        recv_ns: int | None = None,
    ) -> bool:
        """Record a foxglove.CompressedImage mirror of a camera frame. The image is encoded here, in the
        caller's thread, to keep the writer thread cheap. False (nothing recorded) when mirrors are off."""
        if not self.config.foxglove_mirrors:
            return False
        data = foxglove_compressed_image(frame, ts_ns, frame_id, fmt)
        return self.write_json(topic, data, FOXGLOVE_COMPRESSED_IMAGE, publish_ns=ts_ns, recv_ns=recv_ns)

    def note_drop(self, topic: str) -> None:
        """Counts a message on `topic` that the caller lost before handing it over (e.g. its own queue was
        full): it goes into the drop counts and the file's drops records like the writer's own drops."""
        with self._cond:
            self._drops[topic] += 1

    def _put(self, item: _Item) -> bool:
        cfg = self.config
        size = len(item.payload)
        share = budget.SHARE[budget.priority(item.topic)]  # mirrors drop first, control last (budget.py)
        with self._cond:
            # The bound is on the backlog (queued + taken by the writer thread, not yet written): that is the
            # memory a stalled disk can pin.
            full = (
                self._accepted - self._processed >= cfg.queue_max_messages * share
                or self._backlog_bytes + size > cfg.queue_max_bytes * share
            )
            if self._closed or full:
                self._drops[item.topic] += 1
                return False
            self._queue.append(item)
            self._backlog_bytes += size
            self._accepted += 1
            self._cond.notify()
        return True

    def close(self, timeout: float | None = 30.0) -> None:
        """Write everything queued, finish the current file (summary, drop metadata) and stop the thread."""
        with self._cond:
            if not self._closed:
                self._closed = True
                self._queue.append(_STOP)
                self._cond.notify()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("MCAP writer thread did not finish within %s s", timeout)

    finish = close

    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def paths(self) -> list[Path]:
        """Files written so far, oldest first (the last one may still be open)."""
        return list(self._paths)

    def _drops_snapshot(self) -> dict[str, int]:
        with self._cond:
            return dict(self._drops)

    def stats(self) -> dict[str, Any]:
        drops = self._drops_snapshot()
        return {
            "written": self._written,
            "flushed": self._flushed,
            "dropped": sum(drops.values()),
            "drops_by_topic": drops,
            "unknown": self._unknown,
            "frames_stored": self._frames_stored,
            "frames_reused": self._frames_reused,
            "errors": self._errors,
            "backlog": self._accepted - self._processed,  # accepted, not yet written (bounded by the queue)
            "files": len(self._paths),
            "bytes": self._bytes_finished + self._bytes_open,  # written by this writer (as of the last flush)
            "deleted_files": len(self._deleted),
            "deleted_bytes": sum(n for _, n in self._deleted),
            "writer_cpu_s": self._writer_thread_cpu_s(),
        }

    @property
    def next_index(self) -> int:
        """The NNNN the next file will get."""
        return self._next_index

    @property
    def deleted(self) -> list[tuple[Path, int]]:
        """Files retention deleted so far, with their sizes, oldest first."""
        return list(self._deleted)

    def _writer_thread_cpu_s(self) -> float:
        """CPU seconds the writer thread has used (read from outside the thread while it runs)."""
        ident = self._thread.ident
        if self._thread.is_alive() and ident is not None:
            try:
                return time.clock_gettime(time.pthread_getcpuclockid(ident))
            except (AttributeError, OSError):  # not Linux, or the thread just ended
                pass
        return self._writer_cpu_s

    # -- writer thread

    def _run(self) -> None:
        interval = self.config.flush_interval_s
        next_flush = time.monotonic() + interval
        stop = False
        while not stop:
            with self._cond:
                if not self._queue:
                    self._cond.wait(max(0.0, next_flush - time.monotonic()))
                batch = list(self._queue)
                self._queue.clear()
            done = done_bytes = 0
            for item in batch:
                if item is _STOP:
                    stop = True
                    break
                self._guarded(self._write_item, item)
                done, done_bytes = done + 1, done_bytes + len(item.payload)
                if done % 64 == 0:  # give the backlog budget back in steps: one lock per item is too costly
                    self._release(done, done_bytes)
                    done = done_bytes = 0
                if time.monotonic() >= next_flush:  # also mid-batch: a backlog must not delay the flush
                    self._guarded(self._flush)
                    next_flush = time.monotonic() + interval
            self._release(done, done_bytes)
            if time.monotonic() >= next_flush:
                self._guarded(self._flush)
                next_flush = time.monotonic() + interval
        self._guarded(self._finish_file)
        self._writer_cpu_s = time.thread_time()

    def _release(self, n: int, n_bytes: int) -> None:
        with self._cond:
            self._processed += n
            self._backlog_bytes -= n_bytes

    def _guarded(self, fn: Any, *args: Any) -> None:
        # A failing disk must not kill the recorder: count, log, carry on (the item is lost).
        try:
            fn(*args)
        except Exception:
            self._errors += 1
            if self._errors & (self._errors - 1) == 0:  # 1st, 2nd, 4th, 8th...: a dead disk must not flood the log
                log.exception("MCAP writer error (%d so far)", self._errors)

    def _write_item(self, item: _Item) -> None:
        f = self._current_file()
        if item.schema_name is None:
            msg_type, ts = peek_type_and_ts(item.payload)
            if msg_type in self._schemas:
                channel = f.channel(item.topic, msg_type, self._schemas[msg_type], "msgpack")
                if msg_type == "transitions" and f.store is not None \
                        and self._write_slim(f, item, channel, item.log_ns if ts is None else ts):
                    return
            else:
                self._unknown += 1
                channel = f.channel(item.topic, GENERIC_SCHEMA_NAME, GENERIC_SCHEMA, GENERIC_ENCODING)
            publish_ns = item.log_ns if ts is None else ts
        elif item.schema_data is not None:
            channel = f.channel(item.topic, item.schema_name, item.schema_data, item.encoding, "protobuf")
            publish_ns = item.publish_ns if item.publish_ns is not None else item.log_ns
        else:
            channel = f.channel(item.topic, item.schema_name, _BUILTIN_JSON_SCHEMAS[item.schema_name], item.encoding)
            publish_ns = item.publish_ns if item.publish_ns is not None else item.log_ns
        f.add(channel, item.log_ns, item.payload, publish_ns)
        self._written += 1

    def _write_slim(self, f: _OpenFile, item: _Item, original: int, publish_ns: int) -> bool:
        """A Transitions message as its new frames (FRAMES_TOPIC) and a TransitionsRef record on a channel of
        its topic that names `original`; False when the payload's frames cannot be found (recorded as is)."""
        slim = f.store.slim(item.payload)
        if slim is None:
            return False
        new, ref = slim
        n = len(np.frombuffer(msgpack.unpackb(ref)[4], _FRAME_ID))
        self._frames_stored += len(new)
        self._frames_reused += n - len(new)
        frames = f.channel(FRAMES_TOPIC, FRAME_SCHEMA_NAME, _BUILTIN_JSON_SCHEMAS[FRAME_SCHEMA_NAME], FRAME_ENCODING)
        for record in new:  # before the record that names them: a reader of a cut file has them first
            f.add(frames, item.log_ns, record, item.log_ns)
        channel = f.channel(item.topic, TRANSITIONS_REF_SCHEMA_NAME, _BUILTIN_JSON_SCHEMAS[TRANSITIONS_REF_SCHEMA_NAME],
                            TRANSITIONS_REF_ENCODING, metadata={ORIGINAL_CHANNEL: str(original)})
        f.add(channel, item.log_ns, ref, publish_ns, sequence_of=original)
        self._written += 1
        return True

    def _current_file(self) -> _OpenFile:
        cfg = self.config
        f = self._file
        rotated = False
        if f is not None:
            too_big = cfg.rotate_bytes is not None and f.stream.tell() >= cfg.rotate_bytes
            too_old = cfg.rotate_s is not None and time.monotonic() - f.opened_monotonic >= cfg.rotate_s
            if too_big or too_old:
                self._finish_file()
                f, rotated = None, True
        if f is None:
            while True:
                path = self._prefix.with_name(f"{self._prefix.name}-{self._next_index:04d}.mcap")
                self._next_index += 1
                try:
                    f = _OpenFile(path, cfg.chunk_size, self._drops_at_last_finish, cfg.frame_store)
                    break
                except FileExistsError:  # someone else's file under our prefix: never overwrite, take the next
                    continue
            self._paths.append(path)
            self._file = f
            if rotated:
                self._enforce_retention()
        return f

    def _enforce_retention(self) -> None:
        """Deletes the oldest files of the prefix, never the open one, until the total fits the budget."""
        limit = self.config.max_total_bytes
        if limit is None:
            return
        open_path = self._file.path if self._file is not None else None
        files = []
        for _, path in sequence_files(self._prefix):
            try:
                files.append((path, path.stat().st_size))
            except FileNotFoundError:
                continue
        total = sum(n for _, n in files)
        for path, n in files:  # oldest first; the open file is the newest, so it is never reached
            if total <= limit or path == open_path:
                break
            path.unlink(missing_ok=True)
            total -= n
            self._deleted.append((path, n))
            log.info("retention: deleted %s (%d bytes; %d bytes left)", path, n, total)

    def _flush(self) -> None:
        f = self._file
        if f is None or not f.dirty:
            return
        f.record_drops(self._drops_snapshot(), only_if_changed=True)
        f.writer.flush()  # ends the open chunk (if it holds messages) and flushes the stream
        if self.config.fsync:
            os.fsync(f.stream.fileno())
        f.dirty = False
        self._flushed = self._written
        self._bytes_open = f.stream.tell()
        if self.config.max_total_bytes is not None and time.monotonic() >= self._next_retention:
            self._next_retention = time.monotonic() + self.config.retention_check_s
            self._enforce_retention()

    def _finish_file(self) -> None:
        f, self._file = self._file, None
        if f is None:
            return
        try:
            cumulative = self._drops_snapshot()
            self._drops_at_last_finish = cumulative
            drops = f.record_drops(cumulative, only_if_changed=False)
            f.writer.add_metadata(DROPS_METADATA, {"total": str(sum(drops.values())), "by_topic": json.dumps(drops)})
            f.writer.finish()
            f.stream.flush()
            if self.config.fsync:
                os.fsync(f.stream.fileno())
        finally:
            self._bytes_finished += f.stream.tell()
            self._bytes_open = 0
            f.stream.close()
        self._flushed = self._written


def sequence_files(path_prefix: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """The files `<path_prefix>-NNNN.mcap` that exist, as (NNNN, path), oldest (lowest number) first."""
    prefix = Path(path_prefix)
    pattern = re.compile(re.escape(prefix.name) + r"-(\d{4,})\.mcap")
    found = []
    if prefix.parent.is_dir():
        for path in prefix.parent.glob(f"{glob.escape(prefix.name)}-*.mcap"):
            m = pattern.fullmatch(path.name)
            if m:
                found.append((int(m.group(1)), path))
    return sorted(found)


def _schema_data(schema: Mapping[str, Any] | str | bytes) -> bytes:
    if isinstance(schema, bytes):
        return schema
    if isinstance(schema, str):
        return schema.encode()
    return _json_schema(schema)


class _OpenFile:
    """One MCAP file being written: its stream, mcap Writer, and schema/channel ids."""

    def __init__(self, path: Path, chunk_size: int, drops_before: dict[str, int], frame_store: int = 0) -> None:
        self.path = path
        self.store = FrameStore(frame_store) if frame_store > 0 else None  # one per file: each file reads alone
        self.stream = open(path, "xb")  # noqa: SIM115 - closed by McapLogWriter._finish_file; never overwrites
        self.writer = Writer(self.stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=LIBRARY)
        self.opened_monotonic = time.monotonic()
        self.drops_before = drops_before
        self.last_drops: dict[str, int] | None = None
        self.schema_ids: dict[tuple[str, str], int] = {}  # (name, schema encoding): JSON and protobuf may share a name
        self.channel_ids: dict[tuple[str, str, str], int] = {}
        self.sequences: dict[int, int] = defaultdict(int)
        self.dirty = False

    def channel(self, topic: str, schema_name: str, schema_data: bytes, encoding: str,
                schema_encoding: str = "jsonschema", metadata: dict[str, str] | None = None) -> int:
        key = (topic, schema_name, encoding)
        channel_id = self.channel_ids.get(key)
        if channel_id is None:
            schema_id = self.schema_ids.get((schema_name, schema_encoding))
            if schema_id is None:
                schema_id = self.writer.register_schema(schema_name, schema_encoding, schema_data)
                self.schema_ids[(schema_name, schema_encoding)] = schema_id
            channel_id = self.writer.register_channel(topic, encoding, schema_id, metadata or {})
            self.channel_ids[key] = channel_id
        return channel_id

    def add(self, channel_id: int, log_ns: int, data: bytes, publish_ns: int, sequence_of: int | None = None) -> None:
        """`sequence_of`: the channel whose sequence numbers the message takes (a TransitionsRef: its original's)."""
        counter = channel_id if sequence_of is None else sequence_of
        sequence = self.sequences[counter]
        self.sequences[counter] = (sequence + 1) & 0xFFFFFFFF
        self.writer.add_message(channel_id, log_time=log_ns, data=data, publish_time=publish_ns, sequence=sequence)
        self.dirty = True

    def record_drops(self, cumulative: dict[str, int], only_if_changed: bool) -> dict[str, int]:
        """Write this file's drop counts to the drops channel; returns them."""
        drops = {t: n - self.drops_before.get(t, 0) for t, n in cumulative.items()}
        drops = {t: n for t, n in drops.items() if n > 0}
        if only_if_changed and drops == (self.last_drops or {}):
            return drops
        channel = self.channel(DROPS_TOPIC, DROPS_SCHEMA_NAME, _BUILTIN_JSON_SCHEMAS[DROPS_SCHEMA_NAME], "json")
        now = time.time_ns()
        self.add(channel, now, json.dumps({"total": sum(drops.values()), "by_topic": drops}).encode(), now)
        self.last_drops = drops
        return drops


# ------------------------------------------------------------------------------------------------ readers


_MAGIC = b"\x89MCAP0\r\n"


class LoggedMessage(NamedTuple):
    topic: str
    schema_name: str | None
    message_encoding: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


class Scan:
    """Front-to-back walk over an MCAP file that stops at the first incomplete or corrupt record.

    Iterating yields (schema, channel, message) of every recoverable message in file order; afterwards
    `finished` tells whether the footer was reached, `error` why reading stopped early (None if it did not).
    A chunk is all or nothing: its CRC is checked before any of its messages is yielded.

    `expand` (default): the messages as received. A TransitionsRef record comes out as the Transitions message
    it stands for, on its original msgpack channel, byte for byte (its frames from the file's store, whose own
    records on FRAMES_TOPIC are read, counted in `frames` and not yielded); a ref that names a frame the file
    lacks is skipped and counted (`bad_refs`). `expand=False`: the records as they are in the file (recover()
    copies them so; another MCAP reader sees them so).
    """

    def __init__(self, path: str | os.PathLike[str], expand: bool = True) -> None:
        self.path = Path(path)
        self.expand = expand
        self.book = FrameBook()
        self.frames = 0  # frame store records read
        self.bad_refs = 0
        self.finished = False
        self.error: str | None = None
        self.chunks = 0
        self.compression: set[str] = set()
        self.metadata: list[Metadata] = []
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}

    def __iter__(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        size = self.path.stat().st_size
        with open(self.path, "rb") as stream:
            head = stream.read(len(_MAGIC))
            if not _MAGIC.startswith(head):
                raise ValueError(f"{self.path} is not an MCAP file (starts with {head!r})")
            if len(head) < len(_MAGIC):
                self.error = f"truncated inside the magic ({size} bytes)"
                return
            stream.seek(0)
            reader = StreamReader(stream, emit_chunks=True, record_size_limit=size)
            records = reader.records
            while True:
                try:
                    record = next(records)
                    inner = [record]
                    if isinstance(record, Chunk):
                        inner = breakup_chunk(record, validate_crc=True)
                        self.chunks += 1
                        self.compression.add(record.compression)
                except StopIteration:
                    self.finished = True
                    return
                except Exception as e:  # truncated or corrupt: whatever mcap raises, stop here
                    self.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                    return
                for r in inner:
                    if isinstance(r, Schema):
                        self.schemas[r.id] = r
                    elif isinstance(r, Channel):
                        self.channels[r.id] = r
                    elif isinstance(r, Metadata):
                        self.metadata.append(r)
                    elif isinstance(r, Message):
                        channel = self.channels.get(r.channel_id)
                        if channel is None:
                            self.error = f"message on unknown channel {r.channel_id}"
                            return
                        schema = self.schemas.get(channel.schema_id)
                        if self.expand and schema is not None and schema.name in (FRAME_SCHEMA_NAME,
                                                                                  TRANSITIONS_REF_SCHEMA_NAME):
                            expanded = self._expand(schema, channel, r)
                            if expanded is None:
                                continue
                            schema, channel, r = expanded
                        yield schema, channel, r

    def _expand(self, schema: Schema, channel: Channel, m: Message) -> tuple[Schema | None, Channel, Message] | None:
        try:
            if schema.name == FRAME_SCHEMA_NAME:
                self.book.add(m.data)
                self.frames += 1
                return None
            original = self.channels[int(channel.metadata[ORIGINAL_CHANNEL])]
            data = self.book.expand(m.data)
        except (KeyError, ValueError, TypeError, msgpack.UnpackException):
            self.bad_refs += 1 if schema.name == TRANSITIONS_REF_SCHEMA_NAME else 0
            return None
        return (self.schemas.get(original.schema_id), original,
                Message(channel_id=original.id, sequence=m.sequence, log_time=m.log_time,
                        publish_time=m.publish_time, data=data))


def iter_messages(
    path: str | os.PathLike[str],
    topics: Iterable[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[LoggedMessage]:
    """Messages of a (possibly truncated) file in file order, log_time in [start_ns, end_ns)."""
    wanted = None if topics is None else set([topics] if isinstance(topics, str) else topics)
    for schema, channel, m in Scan(path):
        if wanted is not None and channel.topic not in wanted:
            continue
        if (start_ns is not None and m.log_time < start_ns) or (end_ns is not None and m.log_time >= end_ns):
            continue
        yield LoggedMessage(
            channel.topic,
            schema.name if schema else None,
            channel.message_encoding,
            m.log_time,
            m.publish_time,
            m.sequence,
            bytes(m.data),
        )


def summarize(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Channels, counts, rates, time span and recorder drops of a (possibly truncated) file."""
    scan = Scan(path)
    per_channel: dict[int, dict[str, Any]] = {}
    last_drops_record: bytes | None = None
    for schema, channel, m in scan:
        c = per_channel.get(channel.id)
        if c is None:
            c = per_channel[channel.id] = {
                "topic": channel.topic,
                "schema": schema.name if schema else None,
                "message_encoding": channel.message_encoding,
                "count": 0,
                "bytes": 0,
                "first_ns": m.log_time,
                "last_ns": m.log_time,
            }
        c["count"] += 1
        c["bytes"] += len(m.data)
        c["first_ns"] = min(c["first_ns"], m.log_time)
        c["last_ns"] = max(c["last_ns"], m.log_time)
        if channel.topic == DROPS_TOPIC:
            last_drops_record = m.data
    for c in per_channel.values():
        span_s = (c["last_ns"] - c["first_ns"]) / 1e9
        c["rate_hz"] = (c["count"] - 1) / span_s if c["count"] > 1 and span_s > 0 else None
    counts: dict[str, int] = defaultdict(int)
    for c in per_channel.values():
        counts[c["topic"]] += c["count"]
    start = min((c["first_ns"] for c in per_channel.values()), default=None)
    end = max((c["last_ns"] for c in per_channel.values()), default=None)
    return {
        "path": str(path),
        "finished": scan.finished,
        "error": scan.error,
        "messages": sum(counts.values()),
        "counts": dict(counts),
        "channels": sorted(per_channel.values(), key=lambda c: c["topic"]),
        "chunks": scan.chunks,
        "compression": sorted(scan.compression),
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9 if start is not None else 0.0,
        "drops": _drops_of(scan.metadata, last_drops_record),
        "stored_frames": scan.frames,  # the frame store's records (not in `counts`: those are as received)
        "bad_refs": scan.bad_refs,
    }


def _drops_of(metadata: list[Metadata], last_record: bytes | None) -> dict[str, Any]:
    # The metadata record is written at finish; a killed file has only the periodic drops records.
    try:
        for md in reversed(metadata):
            if md.name == DROPS_METADATA:
                by_topic = json.loads(md.metadata["by_topic"])
                return {"total": int(md.metadata["total"]), "by_topic": by_topic, "source": "metadata"}
        if last_record is not None:
            record = json.loads(last_record)
            return {"total": int(record["total"]), "by_topic": record["by_topic"], "source": "channel"}
    except (KeyError, TypeError, ValueError) as e:
        return {"total": None, "by_topic": {}, "source": f"unreadable: {e}"}
    return {"total": 0, "by_topic": {}, "source": None}


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> int:
    """Write a clean, finished copy of the recoverable part of `src` to `dst`; returns its message count
    (as summarize() counts them: the frame store's records are not messages of their own)."""
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError("recover() needs a destination other than the source")
    scan = Scan(src, expand=False)  # the records as they are: a frame store stays one
    n = 0
    with open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library=LIBRARY)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}

        def register(channel: Channel) -> int:
            if channel.id in channel_ids:
                return channel_ids[channel.id]
            schema_id = 0
            schema = scan.schemas.get(channel.schema_id)
            if schema is not None:
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                schema_id = schema_ids[schema.id]
            metadata = dict(channel.metadata)
            if ORIGINAL_CHANNEL in metadata:  # a TransitionsRef channel names its original by id: renumbered
                original = scan.channels.get(int(metadata[ORIGINAL_CHANNEL]))
                if original is not None:
                    metadata[ORIGINAL_CHANNEL] = str(register(original))
            channel_ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id,
                                                              metadata)
            return channel_ids[channel.id]

        for _schema, channel, m in scan:
            writer.add_message(register(channel), m.log_time, m.data, m.publish_time, m.sequence)
            n += channel.topic != FRAMES_TOPIC  # counted as summarize() counts: frames are part of their segments
        for md in scan.metadata:
            writer.add_metadata(md.name, dict(md.metadata))
        writer.add_metadata("facefind.recovered", {"source": str(src), "error": scan.error or ""})
        writer.finish()
    return n


def recording_files(run: Path) -> list[Path]:
    """The MCAP files of a run, oldest first (rotation numbers sort by name)."""
    run = Path(run)
    if run.is_file():
        return [run]
    if not run.is_dir():
        raise FileNotFoundError(f"{run} is neither a run folder nor an MCAP file")
    files = sorted(run.glob("*.mcap")) or sorted(run.rglob("*.mcap"))
    if not files:
        raise FileNotFoundError(f"no *.mcap recording in {run}")
    return files
