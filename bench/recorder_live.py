"""The live recorder on the bus: does it slow a publisher down, and does it keep up?

A router and the recorder run as their own processes (the `facefind up` command lines); this process
publishes `--n` Transitions segments (20 steps, 148 KB, BLOCK, as an actor does) as fast as Zenoh takes them,
to a counting subscriber in a second process (the learner's place), in three set-ups:

  no recorder | a 2nd counting subscriber instead (the cost of any 2nd receiver) | recorder with Foxglove
  mirrors | recorder --no-mirrors

and prints the publisher's rate, what the counting subscriber got, and the recorder's counts (received,
written, dropped by the writer, not mirrored), CPU seconds (from /proc) and how long its Zenoh callback
held the receive thread. On a shared 2-core machine the
absolute rates move with the load; compare the rows of one run.

    .venv/bin/python bench/recorder_live.py [--n 2000]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from facefind_common.transport import bus, wire
from facefind_common.utils.net import free_port

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}

COUNTER = textwrap.dedent("""
    import sys, threading, time, zenoh
    from facefind_common.transport import bus
    n = 0
    def on(sample):
        global n
        n += 1
    with bus.open_session("client", connect=[sys.argv[1]]) as s:
        sub = s.declare_subscriber(bus.transitions_key("arm"), zenoh.handlers.Callback(on, indirect=False))
        token = bus.declare_alive(s, "arm", "counter")
        print("ready", flush=True)
        expected = int(sys.stdin.readline())
        deadline = time.monotonic() + 30
        while n < expected and time.monotonic() < deadline:  # puts return before delivery
            time.sleep(0.01)
        print(n, flush=True)
""")
# The recorder with a shorter GIL switch interval (--switch-interval): is its Zenoh thread waiting for the GIL?
RECORDER = "import sys; sys.setswitchinterval(float(sys.argv[1])); from services.recorder.recorder import main; " \
           "sys.exit(main(sys.argv[2:]))"



def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def payloads(n_distinct: int = 32) -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n_distinct):
        # camera-like: a smooth gradient with noise (zstd and PNG see realistic content, not zeros or noise)
        base = np.add.outer(np.arange(84), np.arange(84)).astype(np.float32)
        frames = np.clip(base[None] + rng.normal(0, 6, (21, 84, 84)) + 40 * np.sin(i + np.arange(21))[:, None, None],
                         0, 255).astype(np.uint8)
        out.append(wire.Transitions(
            rig="arm", actor="bench", episode=i, frames=frames, actions=rng.integers(0, 8, 20, dtype=np.uint8),
            rewards=np.full(20, -0.05, np.float32), terminated=np.zeros(20, bool), truncated=np.zeros(20, bool),
            weights_version=np.zeros(20, np.int64)).encode())
    return out


def run_case(endpoint: str, n: int, recorder_args: list[str] | None, out: Path, counters: int = 1,
             switch_interval: float | None = None) -> dict:
    others = [subprocess.Popen([sys.executable, "-c", COUNTER, endpoint], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True, cwd=REPO, env=ENV) for _ in range(counters)]
    recorder = None
    result: dict = {}
    try:
        assert all(c.stdout.readline().strip() == "ready" for c in others)
        with bus.open_session("client", connect=[endpoint]) as session:
            rec_stats = bus.Inbox(session, bus.stats_key("arm", "recorder"), capacity=256, expect=wire.Stats)
            if recorder_args is not None:
                start = ["-m", "services.recorder"] if switch_interval is None else \
                    ["-c", RECORDER, str(switch_interval)]
                recorder = subprocess.Popen(
                    [sys.executable, *start, "--rig", "arm", "--connect", endpoint, "--out", str(out),
                     "--stats-s", "0.2", *recorder_args], stdout=subprocess.DEVNULL, cwd=REPO, env=ENV)
                assert rec_stats.get(60) is not None, "recorder did not come up"
            pub = bus.declare_publisher(session, bus.transitions_key("arm", "bench"))
            assert bus.wait_for_subscribers(pub, 10)
            data = payloads()
            cpu0 = cpu_s(recorder.pid) if recorder else 0.0
            t0 = time.perf_counter()
            for i in range(n):
                pub.put(data[i % len(data)])
            put_s = time.perf_counter() - t0
            result.update(put_per_s=n / put_s, put_mb_per_s=n * len(data[0]) / put_s / 1e6)
            if recorder is not None:
                deadline = time.monotonic() + 60
                v: dict = {}
                callback_max_ms = 0.0
                while time.monotonic() < deadline:
                    msg = rec_stats.get(1.0)
                    if msg is not None:
                        v = msg.values
                        callback_max_ms = max(callback_max_ms, v["callback_max_ms"])
                        if v["received"] >= n and v["backlog"] == 0 and v.get("mirror/backlog", 0) == 0:
                            result["caught_up_s"] = time.perf_counter() - t0
                            break
                result.update(callback_mean_us=v["callback_s"] / max(v["received"], 1) * 1e6,
                              callback_max_ms=callback_max_ms)
                result.update(received=v.get("received"),
                              written=v.get("written"), dropped=v.get("dropped"),
                              not_mirrored=v.get("mirror/dropped"), recorder_cpu_s=cpu_s(recorder.pid) - cpu0)
        for c in others:
            c.stdin.write(f"{n}\n")
            c.stdin.flush()
        result["subscriber_got"] = min(int(c.stdout.readline()) for c in others)
    finally:
        for p in (recorder, *others):
            if p is not None:
                p.terminate()
                p.wait(30)
    if recorder is not None:
        result["file_mb"] = sum(f.stat().st_size for f in out.glob("*.mcap")) / 1e6
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=2000, help="segments per case")
    p.add_argument("--switch-interval", type=float, default=None, help="the recorder's sys.setswitchinterval")
    args = p.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint],
                              stdout=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    try:
        assert "router listening" in router.stdout.readline()
        with tempfile.TemporaryDirectory() as tmp:
            cases = {"no recorder": (None, 1), "2nd counter, no recorder": (None, 2),
                     "recorder, mirrors": ([], 1), "recorder --no-mirrors": (["--no-mirrors"], 1)}
            print(f"{args.n} Transitions segments of {len(payloads(1)[0]) / 1e3:.0f} kB, one publisher, BLOCK")
            for name, (rec_args, counters) in cases.items():
                r = run_case(endpoint, args.n, rec_args, Path(tmp) / name.replace(" ", "_"), counters,
                             args.switch_interval)
                line = (f"{name:<24} put {r['put_per_s']:7.0f} msg/s ({r['put_mb_per_s']:6.1f} MB/s), "
                        f"subscriber got {r['subscriber_got']}")
                if rec_args is not None:
                    caught_up = f"{r['caught_up_s']:.1f} s" if "caught_up_s" in r else "(not within 60 s)"
                    line += (f"; recorder received {r['received']}, dropped {r['dropped']}, not mirrored "
                             f"{r['not_mirrored']}, caught up after {caught_up}, CPU {r['recorder_cpu_s']:.1f} s, "
                             f"file {r['file_mb']:.0f} MB; Zenoh thread in the callback: mean "
                             f"{r['callback_mean_us']:.0f} us, max {r['callback_max_ms']:.1f} ms")
                print(line, flush=True)
    finally:
        router.terminate()
        router.wait(10)


if __name__ == "__main__":
    main()
