"""CPU and memory of the emulated camera (`python -m services.camera_emulator`) while it stands still.

Starts `python -m services.camera_emulator --persons 0 --time-scale 0.25` (as `facefind up` and Compose
run it) on free loopback ports, optionally attaches an MJPEG client (a thread that reads the stream's bytes
and counts frames, as the bridge's grabber would, without decoding them here), optionally drives the
camera to `--moves` random grid poses over VISCA/UDP first (what a collecting bridge does: this is where
a per-pose frame cache grows), then samples the emulator's CPU% (utime + stime from /proc/PID/stat) and
RSS (/proc/PID/status) for `--seconds` while the camera stands still, and prints the figures.

    .venv/bin/python bench/emulator_cost.py [--seconds 30] [--client] [--moves 0] [--json]

Figures are for this machine's load: the script prints `uptime`'s load average beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import select
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from facefind_common.camera.driver import PTZCamera  # noqa: E402
from facefind_common.camera.visca import EVI_D70  # noqa: E402
from facefind_common.core.grid import ptz_grid  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def start_simcam(extra: list[str]) -> tuple[subprocess.Popen, dict]:
    cmd = [sys.executable, "-m", "services.camera_emulator", "--persons", "0", "--time-scale", "0.25",
           "--serial-port", "0", "--tcp-port", "0", "--udp-port", "0", "--http-port", "0", *extra]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], 60.0)
    if not ready:
        proc.kill()
        raise SystemExit("simcam did not print its URLs within 60 s")
    return proc, json.loads(proc.stdout.readline())


def cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of proc(5))


def memory_kb(pid: int) -> dict[str, int]:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile", "Threads"):
                out[key] = int(value.split()[0])
    return out


class MjpegClient:
    """Reads the stream and counts frames (boundaries); stops at close()."""

    def __init__(self, url: str):
        self.frames = 0
        self.bytes = 0
        self._stop = threading.Event()
        self._resp = urllib.request.urlopen(url, timeout=10.0)
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                chunk = self._resp.read1(65536)
                if not chunk:
                    return
                self.bytes += len(chunk)
                self.frames += chunk.count(b"--frame\r\n")
        except OSError:
            pass

    def close(self) -> None:
        self._stop.set()
        self._resp.close()
        self._thread.join(5.0)


def drive(url: str, moves: int, seed: int) -> float:
    """Absolute moves to `moves` random grid poses, each waited for; returns the seconds it took."""
    grid = ptz_grid()
    rng = random.Random(seed)
    t0 = time.monotonic()
    with PTZCamera(url) as cam:
        for _ in range(moves):
            pose = grid.pose(grid.unflat(rng.randrange(grid.size)))
            cam.absolute_units(EVI_D70.rad_to_units(-pose["pan"]), EVI_D70.rad_to_units(pose["tilt"]))
    return time.monotonic() - t0


def frame_counts(control_url: str) -> dict:
    with urllib.request.urlopen(control_url, timeout=5.0) as r:
        state = json.loads(r.read())
    return {k: state[k] for k in ("renders", "frames_served") if k in state}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0, help="standing-still sampling time (default 30)")
    p.add_argument("--client", action="store_true", help="attach an MJPEG client while sampling")
    p.add_argument("--moves", type=int, default=0, help="random grid moves before sampling (default 0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON line instead of text")
    p.add_argument("simcam_args", nargs="*", help="extra simcam flags (after --)")
    args = p.parse_args()

    proc, urls = start_simcam(args.simcam_args)
    client = None
    try:
        pid = proc.pid
        started = memory_kb(pid)
        client = MjpegClient(urls["mjpeg"]) if args.client else None
        m0 = cpu_ticks(pid)
        move_s = drive(urls["udp"], args.moves, args.seed) if args.moves else 0.0
        move_cpu = 100.0 * (cpu_ticks(pid) - m0) / TICK / move_s if args.moves else 0.0
        time.sleep(1.0)  # let the last move's frames pass
        frames0 = client.frames if client else 0
        counts0 = frame_counts(urls["control"])
        c0, t0 = cpu_ticks(pid), time.monotonic()
        peak_rss = 0
        while time.monotonic() - t0 < args.seconds:
            time.sleep(0.5)
            peak_rss = max(peak_rss, memory_kb(pid)["VmRSS"])
        c1, t1 = cpu_ticks(pid), time.monotonic()
        mem = memory_kb(pid)
        counts1 = frame_counts(urls["control"])
        fps = ((client.frames - frames0) / (t1 - t0)) if client else 0.0
        result = {
            "client": bool(client), "moves": args.moves, "move_s": round(move_s, 1),
            "cpu_percent_while_moving": round(move_cpu, 1),
            "seconds": round(t1 - t0, 1), "cpu_percent_of_a_core": round(100.0 * (c1 - c0) / TICK / (t1 - t0), 1),
            "rss_mb": round(mem["VmRSS"] / 1024, 1), "rss_peak_sampled_mb": round(peak_rss / 1024, 1),
            "rss_high_water_mb": round(mem["VmHWM"] / 1024, 1), "rss_anon_mb": round(mem["RssAnon"] / 1024, 1),
            "rss_file_mb": round(mem["RssFile"] / 1024, 1), "rss_at_start_mb": round(started["VmRSS"] / 1024, 1),
            "threads": mem["Threads"], "client_fps": round(fps, 1),
            **{f"{k}_while_still": counts1[k] - counts0.get(k, 0) for k in counts1},
            "load_average": os.getloadavg(),
        }
    finally:
        if client is not None:
            client.close()
        proc.terminate()
        proc.wait(10)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:28s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
