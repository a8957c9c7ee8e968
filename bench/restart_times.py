"""Restart time per service under `facefind up`'s supervisor: SIGKILL -> back in the membership.

    .venv/bin/python bench/restart_times.py [--dataset CAPTURE] [--backoff 1.0] [--settle 5]

Starts `facefind up` (ptz, one replay actor, evaluator, recorder, camera emulator and bridge, on free ports),
waits until every service is live and the learner learns, then kills one child at a time and times
  pid      kill -> the supervisor started its new process (the back-off, 1 s by default)
  back     kill -> its liveliness token is on the bus again (the camera emulator has none: its new process;
           the router: every service reconnected and live again)
The times include the service's own start-up (Python imports, torch, the capture): on a loaded 2-core
machine most of it. Prints one line per service and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

MEMBERS = ["learner", "actor-0", "evaluator", "recorder", "bridge"]
DRIVER = """
import sys
from pathlib import Path
from facefind_common.ops.supervise import RestartPolicy
from facefind_common.ops.up import UpConfig, run
a = sys.argv[1:]
sys.exit(run(UpConfig(rig="ptz", actors=1, env="replay", dataset=Path(a[0]), port=int(a[1]), run_dir=Path(a[2]),
                      camera_ports=(int(a[3]), int(a[4])), restart=RestartPolicy(backoff_initial_s=float(a[5])),
                      learner_args=["--set", "learning_starts=200", "--set", "torch_threads=1"])))
"""


def wait_for(predicate, timeout: float, what: str, step: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise SystemExit(f"not within {timeout:.0f} s: {what}")


def pids(run_dir: Path) -> dict:
    try:
        return {k: v["pid"] for k, v in json.loads((run_dir / "children.json").read_text()).items()}
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def main() -> None:
    from netutil import free_port

    from facefind_common.transport import auth, bus

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=None, help="ptz capture (default: a small synthetic one)")
    p.add_argument("--backoff", type=float, default=1.0, help="the supervisor's first back-off (default 1 s)")
    p.add_argument("--settle", type=float, default=5.0, help="seconds between kills")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="restart-times-"))
    dataset = args.dataset
    if dataset is None:
        from synthetic import centred_at, make_capture

        from facefind_common.core.grid import ptz_grid

        dataset = make_capture(tmp / "ptz-p0.mcap", ptz_grid(), centred_at((13, 20), scale=0.05))
    run_dir, port = tmp / "run", free_port()
    up = subprocess.Popen([sys.executable, "-c", DRIVER, str(dataset), str(port), str(run_dir), str(free_port()),
                           str(free_port()), str(args.backoff)], stdout=open(tmp / "up.out", "w"),
                          stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        wait_for(lambda: (run_dir / "secrets" / "router.json5").exists() and pids(run_dir).get("router"), 60,
                 "the router")
        time.sleep(1.0)
        extra = auth.client_settings("operator", run_dir / "secrets")
        with bus.open_session("client", connect=[f"tcp/127.0.0.1:{port}"], extra=extra) as session, \
                bus.Membership(session, "ptz") as members:
            wait_for(lambda: set(MEMBERS) <= set(members.live), 180, "every service live")
            time.sleep(args.settle)
            print(f"{'service':<16}{'pid (s)':>9}{'back (s)':>10}   load average {os.getloadavg()[0]:.2f}")
            for name in ["actor-0", "evaluator", "recorder", "bridge", "camera-emulator", "learner", "router"]:
                old = pids(run_dir)[name]
                t0 = time.monotonic()
                os.kill(old, signal.SIGKILL)
                wait_for(lambda name=name, old=old: pids(run_dir).get(name) not in (None, old), 120,
                         f"{name}'s new process")
                t_pid = time.monotonic() - t0
                if name in MEMBERS:
                    wait_for(lambda name=name: name in members.live, 120, f"{name} live")
                elif name == "router":
                    wait_for(lambda: not set(MEMBERS) <= set(members.live), 10, "the services gone", step=0.01)
                    wait_for(lambda: set(MEMBERS) <= set(members.live), 120, "every service live again")
                print(f"{name:<16}{t_pid:>9.2f}{time.monotonic() - t0:>10.2f}   load average "
                      f"{os.getloadavg()[0]:.2f}", flush=True)
                time.sleep(args.settle)
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(60)
    print(f"up exit status {up.returncode}; run folder {run_dir}")


if __name__ == "__main__":
    main()
