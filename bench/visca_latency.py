"""Control-step latency over emulated VISCA links, and how stale the MJPEG frames are after a move.

One step is what the PTZ bridge does per DQN action: RelativePosition -> ACK -> completion -> the first
MJPEG frame that shows the new pose -> Haar detection (facefind_common.core.mdp.FaceDetector). The emulator
runs in its own process (python -m facefind_common.camera.emulator) at time scale 1, so move times are the
EVI-D70 row's (see facefind_common.camera.visca.EVI_D70: the speed table is an assumption); the serial link is
serial-over-TCP paced at the baud rate (10 bits a byte, 1.04 ms at 9600), the UDP link is VISCA over IP.

Frames are matched to poses with the pose stamp the emulator draws into its test pattern, so "stale" is
exact: a frame read after the completion that still shows another pose.

Two ways of reading frames are measured:
  direct:  cv2.VideoCapture.read() in the control loop after the completion; frames produced while the
           loop was busy wait in FFmpeg's and the socket's buffers and must be read and thrown away;
  grabber: a thread reads the stream all the time and keeps the latest frame; the loop takes the first
           frame that arrived after the completion and shows the new pose.

Usage: .venv/bin/python bench/visca_latency.py [--steps 100] [--direct-steps 30] [--transports serial,udp]
About 2.5 minutes on a 2-core machine; the direct rows are slow by nature (they read every buffered frame),
so they run fewer steps.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facefind_common.camera.driver import PTZCamera  # noqa: E402
from facefind_common.camera.emulator import read_pose_stamp  # noqa: E402
from facefind_common.camera.visca import EVI_D70, PAPER_LIMITS, ptz_action_units  # noqa: E402
from facefind_common.core.mdp import FaceDetector  # noqa: E402


def start_emulator(args) -> tuple[subprocess.Popen, dict]:
    cmd = [sys.executable, "-m", "facefind_common.camera.emulator", "--serial-port", "0", "--tcp-port", "-1",
           "--udp-port", "0", "--http-port", "0", "--time-scale", "1", "--baud", str(args.baud),
           "--fps", str(args.fps), "--scene", "face", "--size", args.size]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
    ready, _, _ = select.select([proc.stdout], [], [], 20.0)
    if not ready:
        proc.kill()
        raise SystemExit("emulator did not start within 20 s")
    return proc, json.loads(proc.stdout.readline())


class Grabber:
    """Reads the stream continuously; keeps the latest frame with its arrival time."""

    def __init__(self, cap: cv2.VideoCapture):
        self.cap, self.cond = cap, threading.Condition()
        self.frame, self.arrived, self.count = None, 0.0, 0
        self.running = True
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while self.running:
            ok, frame = self.cap.read()
            if not ok:
                break
            with self.cond:
                self.frame, self.arrived, self.count = frame, time.perf_counter(), self.count + 1
                self.cond.notify_all()

    def after(self, t: float, want, timeout: float = 3.0):
        """First frame that arrived after t and satisfies want(frame); returns (frame, frames skipped)."""
        deadline, seen, skipped = time.perf_counter() + timeout, self.count, 0
        with self.cond:
            while True:
                if self.count != seen and self.arrived > t:
                    seen = self.count
                    if want(self.frame):
                        return self.frame, skipped
                    skipped += 1
                left = deadline - time.perf_counter()
                if left <= 0:
                    raise TimeoutError("no fresh frame")
                self.cond.wait(left)

    def stop(self):
        self.running = False
        self.thread.join(2.0)


def run(url: str, mjpeg: str, mode: str, steps: int, seed: int) -> dict[str, list[float]]:
    rng = random.Random(seed)
    detector = FaceDetector()
    cap = cv2.VideoCapture(mjpeg, cv2.CAP_FFMPEG)
    buffersize_set = cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    if not cap.isOpened():
        raise SystemExit(f"cannot open {mjpeg}")
    grabber = Grabber(cap) if mode == "grabber" else None
    out: dict[str, list[float]] = {k: [] for k in ("ack", "move", "frame", "detect", "total", "stale")}
    out["buffersize_set"] = [float(buffersize_set)]
    actions = ptz_action_units()
    with PTZCamera(url) as cam:
        cam.home()
        pose = cam.position_units()
        for _ in range(steps):
            while True:  # a policy's out-of-range action costs no camera time; pick a legal one to measure
                d_pan, d_tilt = rng.choice(actions)
                target = (pose[0] + d_pan, pose[1] + d_tilt)
                if PAPER_LIMITS.contains(EVI_D70, *target):
                    break
            want = lambda f, target=target: read_pose_stamp(f) == target  # noqa: E731
            t0 = time.perf_counter()
            cam.relative_units(d_pan, d_tilt, wait=False)
            t_ack = time.perf_counter()
            cam.wait_completion()
            t_done = time.perf_counter()
            if grabber is None:
                stale = 0
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        raise SystemExit("stream ended")
                    if want(frame):
                        break
                    stale += 1
                    if stale > 300:
                        raise SystemExit("the new pose never showed")
            else:
                frame, stale = grabber.after(t_done, want)
            t_frame = time.perf_counter()
            detector.detect(np.ascontiguousarray(frame[:, :, ::-1]))
            t_det = time.perf_counter()
            pose = target
            for k, val in (("ack", t_ack - t0), ("move", t_done - t_ack), ("frame", t_frame - t_done),
                           ("detect", t_det - t_frame), ("total", t_det - t0), ("stale", stale)):
                out[k].append(val)
    if grabber is not None:
        grabber.stop()
    cap.release()
    return out


def pct(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=float), q))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100, help="steps per grabber row")
    p.add_argument("--direct-steps", type=int, default=30, help="steps per direct row")
    p.add_argument("--transports", default="serial,udp")
    p.add_argument("--modes", default="grabber,direct")
    p.add_argument("--baud", type=int, default=9600)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", default="640x480")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    print(f"# {platform.python_implementation()} {platform.python_version()}, OpenCV {cv2.__version__}, "
          f"{os.cpu_count()} CPUs; {args.steps} steps per grabber row, {args.direct_steps} per direct row; "
          f"video {args.size} @ {args.fps:g} fps; "
          f"serial {args.baud} baud 8N1 ({10_000 / args.baud:.2f} ms/byte); "
          f"emulator time scale 1")
    proc, urls = start_emulator(args)
    try:
        header = (f"{'link':7} {'frames':8} {'segment':24} {'p50 ms':>8} {'p99 ms':>8} {'mean ms':>8}")
        print(header)
        print("-" * len(header))
        stale_rows = []
        for transport in args.transports.split(","):
            for mode in args.modes.split(","):
                steps = args.direct_steps if mode == "direct" else args.steps
                r = run(urls[transport], urls["mjpeg"], mode, steps, args.seed)
                names = (("ack", "command -> ACK"), ("move", "ACK -> completion"),
                         ("frame", "completion -> new frame"), ("detect", "Haar detect"),
                         ("total", "step total"))
                for key, label in names:
                    ms = [1000 * x for x in r[key]]
                    print(f"{transport:7} {mode:8} {label:24} {pct(ms, 50):8.1f} {pct(ms, 99):8.1f} "
                          f"{np.mean(ms):8.1f}")
                stale_rows.append((transport, mode, r["stale"], r["buffersize_set"][0]))
        print()
        print("stale frames read and discarded after the completion before one showed the new pose:")
        for transport, mode, stale, bs in stale_rows:
            print(f"  {transport:7} {mode:8} p50 {pct(stale, 50):4.0f}  p99 {pct(stale, 99):4.0f}  "
                  f"max {max(stale):3.0f}  mean {np.mean(stale):5.2f}   "
                  f"(CAP_PROP_BUFFERSIZE=1 accepted: {bool(bs)})")
    finally:
        proc.terminate()
        proc.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
