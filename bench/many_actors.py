"""Many actors: how the learner's ingest, its updates/s and weights delivery scale with the number of actors.

For each actor count (default 2, then 16) on one loopback router: the router, the learner and N light replay
actors (a synthetic capture on the real ptz grid: no rendering), each its own process started by its
command line, as `facefind up` starts them. After the learner's warm-up, a --seconds window is measured from
a probe session on the same router:

- ingest: transitions inserted by the learner per second (its Stats `inserted`);
- learner updates/s (its Stats `updates`);
- weights delivery latency: probe receive time - the weights message's send time (wire `ts`), p50/p95/max,
  with every actor also subscribed (the router fans each weights message out to N + 1 subscribers); the
  learner publishes every --publish-every 20 updates here (its default is 100) to have a sample;
- staleness: the learner's mean (updates - weights version the experience was acted with);
- the actors' env steps/s together, and the time they spent throttled by the learner's credit;
- the cores each part used over the window (router, learner, all actors together; /proc CPU time).

    .venv/bin/python bench/many_actors.py                     # 2 and 16 actors, 60 s each (~5 min on 2 cores)
    .venv/bin/python bench/many_actors.py --actors 2 4 16 --seconds 90
    .venv/bin/python bench/many_actors.py --replay-ratio 8    # a hungrier learner: 4 transitions per update

At the learner's default replay ratio (32 samples per transition, batch 32: one update per transition) the
actors throttle to what the learner can use, so ingest follows updates/s; a lower --replay-ratio shows
whether the actors and the router can feed more. Prints a table and one JSON line; the load average is
printed beside it (2 shared cores: every actor takes CPU from the learner).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT)]

import zenoh  # noqa: E402

from facefind_common.recording.mcaplog import peek_type_and_ts  # noqa: E402
from facefind_common.transport import bus, wire  # noqa: E402
from facefind_common.utils.net import free_port  # noqa: E402
from facefind_common.utils.procs import Child, service_argv  # noqa: E402

RIG = "ptz"


class Probe:
    """Learner and actor Stats plus weights arrival times, from one client session."""

    def __init__(self, session: zenoh.Session):
        self.lock = threading.Lock()
        self.learner: list[tuple[float, dict]] = []
        self.actors: dict[str, list[tuple[float, dict]]] = {}
        self.latency_s: list[tuple[float, float]] = []  # (receive time, latency)
        self.counter = wire.DecodeCounter()
        self._subs = [
            session.declare_subscriber(bus.stats_key(RIG), zenoh.handlers.Callback(self._on_stats, indirect=False)),
            session.declare_subscriber(bus.weights_key(RIG),
                                       zenoh.handlers.Callback(self._on_weights, indirect=False)),
        ]

    def _on_stats(self, sample: zenoh.Sample) -> None:
        msg = self.counter.decode(sample.payload.to_bytes(), expect=wire.Stats)
        if msg is None:
            return
        with self.lock:
            if msg.component == "learner":
                self.learner.append((time.monotonic(), msg.values))
            else:
                self.actors.setdefault(msg.component, []).append((time.monotonic(), msg.values))

    def _on_weights(self, sample: zenoh.Sample) -> None:
        now_ns = time.time_ns()
        _, ts = peek_type_and_ts(sample.payload.to_bytes())  # the envelope only, not the tensors
        if ts:
            with self.lock:
                self.latency_s.append((time.monotonic(), (now_ns - ts) / 1e9))

    def updates(self) -> int:
        with self.lock:
            return int(self.learner[-1][1]["updates"]) if self.learner else -1

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def delta(history: list[tuple[float, dict]], key: str, t0: float, t1: float) -> tuple[float, float] | None:
    points = [(t, float(v[key])) for t, v in history if t0 <= t <= t1 and isinstance(v.get(key), int | float)]
    if len(points) < 2:
        return None
    return points[-1][1] - points[0][1], points[-1][0] - points[0][0]


def cpu_s(child: Child) -> float:
    """User + system CPU seconds of a child so far (/proc/PID/stat), 0 once it is gone."""
    try:
        fields = Path(f"/proc/{child.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stop(children: list[Child]) -> None:
    """SIGTERM to the services, then the router; SIGKILL what is left after 30 s (a learner saving its
    checkpoint on a machine at load 50 takes that long)."""
    for group in (children[1:], children[:1]):
        for c in group:
            c.signal(signal.SIGTERM)
        deadline = time.monotonic() + 30
        for c in group:
            try:
                c.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()


def run_one(n: int, args, capture: Path, work: Path) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {"FACEFIND_SECRETS": "", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    logs = work / f"n{n}"
    shutil.rmtree(logs, ignore_errors=True)  # a learner run folder left from before would resume
    logs.mkdir(parents=True)
    children = [Child("router", service_argv("services.router", "--listen", endpoint), logs / "router.log", env=env)]
    learner_args = ["--rig", RIG, "--connect", endpoint, "--run-dir", str(logs / "run"), "--progress-every", "0",
                    "--set", f"learning_starts={args.learning_starts}", "--publish-every", str(args.publish_every)]
    if args.replay_ratio is not None:
        learner_args += ["--replay-ratio", str(args.replay_ratio)]
    try:
        deadline = time.monotonic() + 60
        while "router listening" not in children[0].tail(5):  # its own start-up takes seconds on a busy machine
            if not children[0].alive or time.monotonic() > deadline:
                raise SystemExit(f"many_actors: the router did not start (logs in {logs})")
            time.sleep(0.2)
        children.append(Child("learner", service_argv("services.learner", *learner_args), logs / "learner.log",
                              env=env))
        for i in range(n):
            children.append(Child(f"actor-{i}", service_argv(
                "services.actor", "--rig", RIG, "--connect", endpoint, "--env", "replay", "--dataset", str(capture),
                "--index", str(i), "--n-actors", str(n), "--progress-every", "0"), logs / f"actor-{i}.log", env=env))
        with bus.open_session("client", connect=[endpoint]) as session:
            probe = Probe(session)
            t_start = time.monotonic()
            deadline = t_start + args.start_deadline_s
            while probe.updates() < 100:
                dead = [c.name for c in children if not c.alive]
                if dead or time.monotonic() > deadline:
                    raise SystemExit(f"many_actors: {n} actors: {'died: ' + str(dead) if dead else 'no updates'} "
                                     f"(logs in {logs})")
                time.sleep(0.5)
            warm = time.monotonic() - t_start
            t0 = time.monotonic()
            cpu0 = [cpu_s(c) for c in children]
            time.sleep(args.seconds)
            t1 = time.monotonic()
            cpu = [(cpu_s(c) - c0) / (t1 - t0) for c, c0 in zip(children, cpu0, strict=True)]
            probe.close()
            with probe.lock:
                learner, actors, latency = list(probe.learner), dict(probe.actors), list(probe.latency_s)
    finally:
        stop(children)
    upd, ins = delta(learner, "updates", t0, t1), delta(learner, "inserted", t0, t1)
    lat = np.array([x for t, x in latency if t0 <= t <= t1])
    steps = [delta(h, "env_steps", t0, t1) for h in actors.values()]
    throttled = [delta(h, "throttled_s", t0, t1) for h in actors.values()]
    stale = [float(v["staleness"]) for t, v in learner if t0 <= t <= t1 and v.get("staleness")]
    return {
        "actors": n, "warm_up_s": round(warm, 1), "window_s": round(t1 - t0, 1),
        "updates_per_s": round(upd[0] / upd[1], 2) if upd else None,
        "ingest_per_s": round(ins[0] / ins[1], 1) if ins else None,
        "actor_env_steps_per_s": round(sum(d / dt for d, dt in filter(None, steps)), 1),
        "actors_reporting": len(actors),
        "throttled_fraction": round(float(np.mean([d / dt for d, dt in filter(None, throttled)])), 3)
        if any(throttled) else None,
        "weights_messages": int(lat.size),
        "weights_latency_ms": {"p50": round(float(np.percentile(lat, 50)) * 1e3, 1),
                               "p95": round(float(np.percentile(lat, 95)) * 1e3, 1),
                               "max": round(float(lat.max()) * 1e3, 1)} if lat.size else None,
        "staleness_updates": round(float(np.mean(stale)), 1) if stale else None,
        # cores used over the window: router, learner, all actors together
        "cpu_cores": {"router": round(cpu[0], 2), "learner": round(cpu[1], 2), "actors": round(sum(cpu[2:]), 2)},
        "load_average": round(os.getloadavg()[0], 1),
    }


def _interrupt(*_) -> None:
    raise KeyboardInterrupt  # SIGTERM unwinds like Ctrl-C: the finally blocks stop every child


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/many_actors.py", description=__doc__.splitlines()[0])
    p.add_argument("--actors", type=int, nargs="+", default=[2, 16])
    p.add_argument("--seconds", type=float, default=60.0, help="measured window per actor count")
    # The default: the actors' start-up allowance together (2000 / N each), so the learner starts with no
    # backlog of owed updates and the window sees the steady state, actors fed by the learner's credit.
    p.add_argument("--learning-starts", type=int, default=2000)
    p.add_argument("--publish-every", type=int, default=20,
                   help="the learner's weights period in updates (its default 100 gives 2-3 a minute here)")
    p.add_argument("--replay-ratio", type=float, default=None, help="the learner's (default: its own, 32)")
    p.add_argument("--start-deadline-s", type=float, default=600.0)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "many-actors", help="logs and the learners' run folders")
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupt)
    from synthetic import centred_at, make_capture

    from facefind_common.core.grid import ptz_grid

    work = args.out
    work.mkdir(parents=True, exist_ok=True)
    capture = make_capture(work / "ptz-synthetic.mcap", ptz_grid(), centred_at((13, 20), scale=0.05))
    rows = []
    for n in args.actors:
        print(f"many_actors: {n} actors (logs in {work / f'n{n}'}) ...", flush=True)
        rows.append(run_one(n, args, capture, work))
        print(f"  {json.dumps(rows[-1])}", flush=True)
    print(f"\nmany_actors on {os.cpu_count()} cores, replay ratio {args.replay_ratio or 'default (32)'}, "
          f"weights every {args.publish_every} updates, window {args.seconds:.0f} s")
    print(f"{'actors':>6} {'updates/s':>9} {'ingest/s':>8} {'actor steps/s':>13} {'throttled':>9} "
          f"{'weights p50/p95/max ms':>22} {'staleness':>9} {'cores r/l/a':>14} {'load':>5}")
    for r in rows:
        lat = r["weights_latency_ms"] or {}
        print(f"{r['actors']:>6} {r['updates_per_s'] or 0:>9.1f} {r['ingest_per_s'] or 0:>8.1f} "
              f"{r['actor_env_steps_per_s']:>13.1f} {r['throttled_fraction'] or 0:>9.2f} "
              f"{'/'.join(str(lat.get(k, '-')) for k in ('p50', 'p95', 'max')):>22} "
              f"{r['staleness_updates'] or 0:>9.1f} "
              f"{'/'.join(str(r['cpu_cores'][k]) for k in ('router', 'learner', 'actors')):>14} "
              f"{r['load_average']:>5.1f}")
    print(json.dumps({"bench": "many_actors", "replay_ratio": args.replay_ratio, "publish_every": args.publish_every,
                      "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
