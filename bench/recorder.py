"""MCAP recorder throughput: the highest offered rate McapLogWriter sustains without drops, and its CPU share.

Payloads are realistic wire messages (msgpack): ~150 KB transitions (a 224x224 RGB camera crop plus two 84x84
states, with sensor noise, so zstd sees camera-like content) and ~200-byte stats. For each load the offered
rate doubles until the writer falls behind, then is bisected twice. A step passes when nothing was dropped
and the backlog emptied within one flush interval (1 s) of the producer stopping. CPU share = CPU seconds /
wall seconds (1.0 = one core busy), for the writer thread and for the whole process (producer included).

    .venv/bin/python bench/recorder.py [--seconds 2] [--dir /tmp]

What a recording costs: `--size FOLDER` prints a recording's MB per hour (file sizes over the recorded
span) and, per kind of channel, its messages, payload MB and zstd MB (the payloads recompressed in 300 KB
chunks, about what the writer's per-second chunks hold); `--mirror-formats FOLDER` encodes the recording's
Transitions frames as the recorder's foxglove.CompressedImage mirrors in PNG and JPEG and prints bytes per
frame (JSON message, zstd) and the JPEG error (docs/recording.md).

    .venv/bin/python bench/recorder.py --size runs/<run>/recording [--mirror-formats runs/<run>/recording]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from facefind_common.recording.mcaplog import McapLogConfig, McapLogWriter

SCHEMAS = {"transition": {"type": "object"}, "stats": {"type": "object"}}


def camera_like_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """Crops of a real photo with per-pixel noise: compresses like camera frames, not like zeros or random."""
    from skimage import data

    rng = np.random.default_rng(seed)
    photo = data.astronaut()  # 512x512x3 uint8
    frames = []
    for _ in range(n):
        y, x = rng.integers(0, 512 - 224, size=2)
        crop = photo[y : y + 224, x : x + 224].astype(np.int16) + rng.normal(0, 3, (224, 224, 3)).astype(np.int16)
        frames.append(np.clip(crop, 0, 255).astype(np.uint8))
    return frames


def transition_payloads(n: int = 64) -> list[bytes]:
    payloads = []
    for i, frame in enumerate(camera_like_frames(n)):
        gray = frame.mean(axis=2).astype(np.uint8)
        state = gray[::2, ::2][:84, :84]
        msg = {
            "t": "transition",
            "v": 1,
            "ts": time.time_ns(),
            "actor": "a0",
            "episode": i,
            "step": i % 20,
            "frame": frame.tobytes(),
            "state": state.tobytes(),
            "next_state": np.roll(state, 3, axis=1).tobytes(),
            "action": i % 8,
            "reward": -0.05,
            "done": False,
        }
        payloads.append(msgpack.packb(msg, use_bin_type=True))
    return payloads


def stats_payloads(n: int = 64) -> list[bytes]:
    rng = np.random.default_rng(1)
    payloads = []
    for i in range(n):
        msg = {"t": "stats", "v": 1, "ts": time.time_ns(), "src": "learner", "step": i}
        msg.update({f"m{k}": float(v) for k, v in enumerate(rng.normal(size=12))})
        payloads.append(msgpack.packb(msg))
    return payloads


@dataclass
class Step:
    rate: float  # offered msg/s (flat out: written msg/s)
    seconds: float  # producer window
    offered: int
    written: int  # by the end of the window + drain
    dropped: int
    drain_s: float | None  # time from the producer stopping to an empty backlog; None: not within 1 s
    wall_s: float
    writer_cpu_s: float
    process_cpu_s: float
    mean_payload: float
    compression_ratio: float  # payload bytes / file bytes

    @property
    def ok(self) -> bool:
        return self.dropped == 0 and self.drain_s is not None

    @property
    def mb_s(self) -> float:
        return self.rate * self.mean_payload / 1e6


def run_step(directory: Path, payloads: list[bytes], key: str, rate: float | None, seconds: float) -> Step:
    """Offer `rate` msg/s (None: as fast as possible) for `seconds`, then allow one flush interval to drain."""
    cfg = McapLogConfig()
    prefix = Path(tempfile.mkdtemp(dir=directory)) / "bench"
    w = McapLogWriter(prefix, SCHEMAS, cfg)
    offered = 0
    cpu0 = time.process_time()
    t0 = time.monotonic()
    end = t0 + seconds
    while (now := time.monotonic()) < end:
        due = int((now - t0) * rate) if rate is not None else offered + 64
        while offered < due:
            w.write(key, payloads[offered % len(payloads)])
            offered += 1
        if rate is not None:
            time.sleep(0.0005)
    stopped = time.monotonic()
    drain_s = None
    if rate is not None:
        while time.monotonic() < stopped + cfg.flush_interval_s:
            if w.stats()["backlog"] == 0:
                drain_s = time.monotonic() - stopped
                break
            time.sleep(0.001)
    s = w.stats()  # measured before close() writes the backlog of an overloaded step
    wall = time.monotonic() - t0
    process_cpu = time.process_time() - cpu0
    w.close(timeout=120)
    mean_payload = sum(len(p) for p in payloads) / len(payloads)
    file_bytes = sum(p.stat().st_size for p in w.paths)
    ratio = w.stats()["written"] * mean_payload / max(file_bytes, 1)
    for p in w.paths:
        p.unlink()
    prefix.parent.rmdir()
    return Step(
        rate if rate is not None else s["written"] / (stopped - t0),
        seconds,
        offered,
        s["written"],
        s["dropped"],
        drain_s,
        wall,
        s["writer_cpu_s"],
        process_cpu,
        mean_payload,
        ratio,
    )


def report(name: str, step: Step) -> None:
    drain = f"{step.drain_s * 1e3:5.0f} ms" if step.drain_s is not None else "  >1 s  "
    print(
        f"  {name:<10} {step.rate:>8.0f} msg/s {step.mb_s:7.1f} MB/s  drops {step.dropped:>7}  drain {drain}  "
        f"CPU share: writer {step.writer_cpu_s / step.wall_s:4.2f} process {step.process_cpu_s / step.wall_s:4.2f}  "
        f"zstd {step.compression_ratio:4.2f}x  {'ok' if step.ok else 'FELL BEHIND'}"
    )


def sweep(directory: Path, name: str, payloads: list[bytes], key: str, start: float, seconds: float) -> Step | None:
    """Double the rate until a step fails, then bisect twice between the last pass and the failure."""
    best, failed, rate = None, None, start
    while failed is None:
        step = run_step(directory, payloads, key, rate, seconds)
        report(name, step)
        best, failed = (step, None) if step.ok else (best, rate)
        rate *= 2
    low = best.rate if best else 0.0
    for _ in range(2):
        rate = (low + failed) / 2
        step = run_step(directory, payloads, key, rate, seconds)
        report(name, step)
        if step.ok:
            best, low = step, rate
        else:
            failed = rate
    return best


def _zstd_bytes(payloads: list[bytes], chunk: int = 300_000) -> int:
    import zstandard

    total, buf = 0, bytearray()
    for p in payloads:
        buf += p
        if len(buf) >= chunk:
            total, buf = total + len(zstandard.compress(bytes(buf))), bytearray()
    return total + (len(zstandard.compress(bytes(buf))) if buf else 0)


def _kind(topic: str) -> str:
    parts = topic.split("/")
    if topic.endswith("/frames") and parts[1] == "recorder":
        return "transitions frames"  # the frame store's records (mcaplog.FrameStore)
    for suffix, name in (("/image", "image mirror"), ("/annotations", "annotations mirror"), ("/step", "step mirror"),
                         ("/plot", "plot mirror"), ("/header", "weights header")):
        if topic.endswith(suffix):
            return name
    return parts[2] if len(parts) > 2 else topic


def recording_size(folder: Path, expand: bool = False) -> None:
    """Per kind, the records as the file holds them (a frame store's records and the segments that name
    them), or with `expand` the messages as received (what a recorder without a frame store writes)."""
    from collections import defaultdict

    from facefind_common.recording import mcaplog

    files = sorted(folder.glob("*.mcap"))
    if not files:
        raise SystemExit(f"no *.mcap in {folder}")
    size = sum(f.stat().st_size for f in files)
    kinds: dict[str, list[bytes]] = defaultdict(list)
    start = end = None
    for f in files:
        for _, channel, m in mcaplog.Scan(f, expand=expand):
            if expand and channel.topic == mcaplog.FRAMES_TOPIC:
                continue  # their bytes are in the expanded segments
            kinds[_kind(channel.topic)].append(m.data)
            start = m.log_time if start is None else min(start, m.log_time)
            end = m.log_time if end is None else max(end, m.log_time)
    span = max((end - start) / 1e9, 1e-9)
    print(f"{folder}: {len(files)} files, {size / 1e6:.1f} MB on disk over {span:.0f} s recorded: "
          f"{size / 1e6 / span * 3600:.0f} MB/hour" + ("; per kind as received (--expand)" if expand else ""))
    total = 0
    for kind, payloads in sorted(kinds.items(), key=lambda kv: -sum(map(len, kv[1]))):
        raw, packed = sum(map(len, payloads)), _zstd_bytes(payloads)
        total += packed
        print(f"  {kind:<19}{len(payloads):>7} msgs {raw / 1e6:>8.1f} MB payload {packed / 1e6:>8.1f} MB zstd "
              f"({packed / 1e6 / span * 3600:>6.0f} MB/h)")
    print(f"  {'all kinds':<19}{'':>7}      {'':>8}            {total / 1e6:>8.1f} MB zstd "
          f"({total / 1e6 / span * 3600:>6.0f} MB/h)")


def mirror_formats(folder: Path) -> None:
    import cv2

    from facefind_common.recording import mcaplog
    from facefind_common.transport import wire
    frames = [np.asarray(f) for p in sorted(folder.glob("*.mcap")) for m in mcaplog.iter_messages(p)
              if m.schema_name == wire.Transitions.TYPE for f in wire.decode(m.data).frames]
    if not frames:
        raise SystemExit(f"no Transitions frames in {folder}")
    print(f"{len(frames)} frames {frames[0].shape}: bytes per mirror frame")
    for fmt, quality in (("png", 0), ("jpeg", 90), ("jpeg", 80)):
        msgs = [mcaplog.foxglove_compressed_image(f, 1_700_000_000_000_000_000 + i, f"a/episode-0/step-{i}", fmt,
                                                  quality or mcaplog.JPEG_QUALITY) for i, f in enumerate(frames)]
        line = (f"  {fmt} q{quality or '-':<3} JSON {np.mean([len(m) for m in msgs]):6.0f} B  on disk (zstd) "
                f"{_zstd_bytes(msgs) / len(frames):6.0f} B")
        if fmt == "jpeg":
            sample = frames[::10]
            decoded = [cv2.imdecode(cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, quality])[1],
                                    cv2.IMREAD_UNCHANGED) for f in sample]
            err = np.mean([np.abs(d.astype(int) - f).mean() for d, f in zip(decoded, sample, strict=True)])
            psnr = np.mean([cv2.PSNR(d, f) for d, f in zip(decoded, sample, strict=True)])
            line += f"  error {err:.2f} grey levels mean, PSNR {psnr:.1f} dB"
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0, help="length of each load step")
    ap.add_argument("--dir", type=Path, default=Path(tempfile.gettempdir()), help="where the files go")
    ap.add_argument("--size", type=Path, default=None, metavar="FOLDER", help="MB per hour of a recording, by kind")
    ap.add_argument("--expand", action="store_true",
                    help="--size: per kind as received, frame store undone (what a recorder without one writes)")
    ap.add_argument("--mirror-formats", type=Path, default=None, metavar="FOLDER",
                    help="PNG vs JPEG image mirrors of a recording's frames")
    args = ap.parse_args()
    if args.size or args.mirror_formats:
        if args.size:
            recording_size(args.size, args.expand)
        if args.mirror_formats:
            mirror_formats(args.mirror_formats)
        return

    transitions, stats = transition_payloads(), stats_payloads()
    print(
        f"payloads: transition {np.mean([len(p) for p in transitions]) / 1e3:.1f} KB, "
        f"stats {np.mean([len(p) for p in stats]):.0f} B; {args.seconds:g} s per step; files in {args.dir}"
    )
    results = {}
    for name, payloads, key, start in [
        ("transition", transitions, "facefind/bench/transitions/a0", 100.0),
        ("stats", stats, "facefind/bench/stats/learner", 4000.0),
    ]:
        print(f"{name}: offered rate doubling, then bisecting (pass: no drops, backlog empty within 1 s)")
        results[name] = sweep(args.dir, name, payloads, key, start, args.seconds)
        print(f"{name}: producer spinning flat out in the same process (drops expected; GIL contention):")
        report(name, run_step(args.dir, payloads, key, None, args.seconds))

    print("sustained without drops (highest passing step):")
    for name, step in results.items():
        if step is None:
            print(f"  {name}: no step passed")
        else:
            report(name, step)


if __name__ == "__main__":
    main()
