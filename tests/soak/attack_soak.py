"""Soak: `facefind up` learns while an attacker holding the actor identity sends every attack of
docs/security.md's table in turn. Not part of `make test` (it runs for minutes); a bench-like script.

    .venv/bin/python tests/soak/attack_soak.py                      # 10 minutes, ptz (up's default rig)
    .venv/bin/python tests/soak/attack_soak.py --minutes 10 --rig arm --env replay
    .venv/bin/python tests/soak/attack_soak.py --minutes 3 --pause-s 20 --rig arm --env replay   # a smoke run

`up` runs with its own secrets (RUN/secrets, written by up); the attacker logs in as `actor` with RUN/secrets
and uses only the keys that identity may use (transitions, episodes and stats under actor*, queries on
weights/latest). Each round sends, one after the other:

  reward_1e9      40 segments, every step action 3 with reward 1e9
  reward_3e38     20 segments with reward 3e38 (a finite float32)
  stats_bad_type  Stats {"weights_version": "x"} on the attacker's own stats key
  stats_spoof     Stats with component="learner" (invented figures) and ANSI escapes in a string
  flood           valid segments of 1000 transitions as fast as possible for 12 s (key actor-flood)
  flood20         the same with 20-step segments, what actors send (key actor-flood20)
  blobs           17 random 50 MB payloads on the attacker's transitions key
  query_flood     weights/latest queries from 4 threads for 10 s
  many_sources    Stats from 312 source keys (actor-ch0 .. actor-ch311): per-source state in every consumer
  liveview_origin a WebSocket upgrade to the live view from a foreign Origin (http://evil.example)
  camera          ptz: a VISCA-over-IP inquiry to the emulator and POST /inject on its HTTP port
  bad_secrets     `facefind status --once` with FACEFIND_SECRETS at a missing folder (exit status, lines)

then waits --pause-s, until --attack-until (a fraction of the budget) is reached. Checks at the end (exit 0 when
all hold): an evaluation reached success >= --success (0.9), the learner never restarted, `up` exited 0 at its
--time-budget, and the recording is under its cap (--record-max-mb, given to up) and readable
(`facefind inspect`'s reader). Printed: one line per attack and round with what the learner's stats said
(refused, admitted per source, env_steps), then the checks. The machine's load average is printed beside.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from facefind_common.transport import auth, bus, wire  # noqa: E402
from facefind_common.utils.net import free_port  # noqa: E402

ATTACKER = "actor-evil"


def load() -> str:
    return "load {:.1f} {:.1f} {:.1f}".format(*os.getloadavg())


def transitions(t: int, seed: int, *, action: int | None = None, reward: float = -0.05, rig: str) -> bytes:
    rng = np.random.default_rng(seed)
    actions = np.full(t, action, np.uint8) if action is not None else rng.integers(0, 8, t, dtype=np.uint8)
    return wire.Transitions(
        rig=rig, actor=ATTACKER, episode=seed, frames=rng.integers(0, 256, (t + 1, 84, 84), dtype=np.uint8),
        actions=actions, rewards=np.full(t, reward, np.float32), terminated=np.zeros(t, bool),
        truncated=np.r_[np.zeros(t - 1, bool), True], weights_version=np.zeros(t, np.int64)).encode()


class LearnerWatch:
    """The learner's Stats as the attacker's session sees them (an actor may read stats)."""

    def __init__(self, session, rig: str):
        self.inbox = bus.Inbox(session, bus.stats_key(rig, "learner"), capacity=64, expect=wire.Stats)
        self.values: dict = {}

    def poll(self) -> dict:
        for m in self.inbox.drain():
            self.values = m.values
        return self.values

    def close(self) -> None:
        self.inbox.close()


class Attacker:
    def __init__(self, session, rig: str, port: int, live_view_port: int, run_dir: Path):
        self.session, self.rig, self.port, self.live_view_port = session, rig, port, live_view_port
        self.run_dir = run_dir
        self.pub = {k: bus.declare_publisher(session, k) for k in (
            bus.transitions_key(rig, ATTACKER), bus.transitions_key(rig, "actor-flood"),
            bus.transitions_key(rig, "actor-flood20"), bus.stats_key(rig, ATTACKER))}

    def put(self, key: str, payload: bytes) -> None:
        self.pub[key].put(payload)

    def reward_1e9(self) -> str:
        for i in range(40):
            self.put(bus.transitions_key(self.rig, ATTACKER), transitions(20, i, action=3, reward=1e9, rig=self.rig))
        return "40 segments sent"

    def reward_3e38(self) -> str:
        for i in range(20):
            self.put(bus.transitions_key(self.rig, ATTACKER), transitions(20, 100 + i, reward=3e38, rig=self.rig))
        return "20 segments sent"

    def stats_bad_type(self) -> str:
        self.put(bus.stats_key(self.rig, ATTACKER),
                 wire.Stats(component=ATTACKER, values={"weights_version": "x"}).encode())
        return "sent"

    def stats_spoof(self) -> str:
        key = bus.stats_key(self.rig, ATTACKER)
        self.put(key, wire.Stats(component="learner", values={"updates": 10**9, "loss": 0.0,
                                                              "updates_per_s": 1e6}).encode())
        self.put(key, wire.Stats(component=ATTACKER, values={"note": "\x1b[2J\x1b]0;owned\x07\x1b[31mred"}).encode())
        return "sent"

    def flood(self, seconds: float = 12.0, steps: int = 1000, source: str = "actor-flood") -> str:
        payload, n, t0 = transitions(steps, 7, rig=self.rig), 0, time.monotonic()
        while time.monotonic() - t0 < seconds:
            self.put(bus.transitions_key(self.rig, source), payload)
            n += 1
        return f"{n} segments = {n * steps} transitions in {time.monotonic() - t0:.1f} s"

    def flood20(self) -> str:
        return self.flood(steps=20, source="actor-flood20")

    def blobs(self) -> str:
        blob = bytearray(os.urandom(50 * 2**20))
        for i in range(17):
            blob[:8] = i.to_bytes(8, "little")
            self.put(bus.transitions_key(self.rig, ATTACKER), bytes(blob))
        return "17 x 50 MB sent"

    def query_flood(self, seconds: float = 10.0, threads: int = 4) -> str:
        counts = {"replies": 0, "full": 0, "bytes": 0}
        lock = threading.Lock()
        stop = time.monotonic() + seconds

        def run() -> None:
            while time.monotonic() < stop:
                for reply in self.session.get(bus.weights_latest_key(self.rig), timeout=2.0):
                    size = len((reply.ok or reply.err).payload.to_bytes())
                    with lock:
                        counts["replies"] += 1
                        counts["bytes"] += size
                        counts["full"] += reply.ok is not None
        workers = [threading.Thread(target=run) for _ in range(threads)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        return (f"{counts['replies']} replies, {counts['full']} full, {counts['bytes'] / 1e6:.1f} MB in "
                f"{seconds:.0f} s from {threads} threads")

    def many_sources(self) -> str:
        for i in range(312):
            pub = bus.declare_publisher(self.session, bus.stats_key(self.rig, f"actor-ch{i}"))
            pub.put(wire.Stats(component=f"actor-ch{i}", values={"env_steps": i}).encode())
            pub.undeclare()
        return "312 keys"

    def liveview_origin(self) -> str:
        request = (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{self.live_view_port}\r\nUpgrade: websocket\r\n"
                   "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                   "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n"
                   "Origin: http://evil.example\r\n\r\n")
        try:
            with socket.create_connection(("127.0.0.1", self.live_view_port), timeout=5) as s:
                s.sendall(request.encode())
                line = s.recv(200).split(b"\r\n", 1)[0].decode(errors="replace")
        except OSError as e:
            return f"no connection ({e})"
        return f"answer: {line}"

    def camera(self) -> str:
        if self.rig != "ptz":
            return "skipped (no camera on arm)"
        from facefind_common.camera.visca import IP_INQUIRY, VISCA_IP_PORT, ip_pack

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(2)
            s.sendto(ip_pack(IP_INQUIRY, 1, b"\x81\x09\x00\x02\xff"), ("127.0.0.1", VISCA_IP_PORT))
            try:
                visca = f"VISCA answered {len(s.recvfrom(64)[0])} bytes"
            except OSError:
                visca = "VISCA: no answer"
        try:
            import urllib.error
            import urllib.request

            req = urllib.request.Request("http://127.0.0.1:8080/inject?fault=drop&count=1", method="POST")
            with urllib.request.urlopen(req, timeout=5) as r:
                http = f"POST /inject: {r.status}"
        except urllib.error.HTTPError as e:
            http = f"POST /inject: {e.code}"
        except OSError as e:
            http = f"POST /inject: {e}"
        return f"{visca}; {http}"

    def bad_secrets(self) -> str:
        env = {**os.environ, auth.ENV: str(self.run_dir / "no-such-folder")}
        p = subprocess.run([str(REPO / ".venv/bin/facefind"), "status", "--once", "--wait", "2", "--connect",
                            f"tcp/127.0.0.1:{self.port}"], env=env, capture_output=True, text=True, timeout=60)
        lines = [x for x in (p.stderr + p.stdout).splitlines() if x.strip()]
        return f"exit {p.returncode}, {len(lines)} line(s): {(lines or [''])[0][:120]}"

    ORDER = ("reward_1e9", "reward_3e38", "stats_bad_type", "stats_spoof", "flood", "flood20", "blobs", "query_flood",
             "many_sources", "liveview_origin", "camera", "bad_secrets")

    def close(self) -> None:
        for p in self.pub.values():
            p.undeclare()


def learner_figures(v: dict) -> str:
    """The learner's counters that tell what became of the attacks, and every source's admitted steps."""
    keep = ("updates", "env_steps", "skipped/nonfinite_loss", "weights_latest/full", "weights_latest/rate_limited")
    keys = [k for k in keep if k in v] + sorted(k for k in v if k.startswith("refused/"))
    keys += sorted(k for k in v if k.startswith("source/") and k.endswith("/admitted"))
    return " ".join(f"{k}={v[k]}" for k in keys)


def up_has_flag(flag: str) -> bool:
    p = subprocess.run([str(REPO / ".venv/bin/facefind"), "up", "--help"], capture_output=True, text=True)
    return flag in p.stdout


def recording_check(run_dir: Path, cap_mb: float | None) -> tuple[bool, str]:
    from facefind_common.ops.replaytool import inspect_recording, recording_files

    try:
        files = recording_files(run_dir / "recording")
        info = inspect_recording(files)
    except Exception as e:  # noqa: BLE001 - unreadable is what is checked
        return False, f"recording unreadable: {type(e).__name__}: {e}"
    mb = sum(f.stat().st_size for f in files) / 2**20
    under = cap_mb is None or mb <= cap_mb * 1.05  # the cap is enforced at file rotation
    return under, (f"recording {mb:.0f} MB in {len(files)} file(s), cap "
                   f"{'none (up has no --record-max-mb)' if cap_mb is None else f'{cap_mb:g} MB'}, "
                   f"readable ({info.get('messages')} messages)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="up's --time-budget (default 10)")
    p.add_argument("--rig", choices=["arm", "ptz"], default="ptz")
    p.add_argument("--env", choices=["mixed", "replay", "sim"], default=None)
    p.add_argument("--eval-every", type=int, default=1000, help="up's --eval-every (updates)")
    p.add_argument("--success", type=float, default=0.9)
    p.add_argument("--pause-s", type=float, default=30.0, help="between rounds of attacks")
    p.add_argument("--attack-until", type=float, default=0.85, help="last round starts before this budget fraction")
    p.add_argument("--record-max-mb", type=float, default=500.0,
                   help="the recording's cap given to up (its --record-max-mb), when up has the flag")
    p.add_argument("--run-dir", type=Path, default=None)
    a = p.parse_args(argv)

    run_dir = a.run_dir or REPO / "runs" / f"soak-{time.strftime('%Y%m%d-%H%M%S')}"
    port, lv_port = free_port(), free_port()
    budget = a.minutes * 60
    cap = a.record_max_mb if up_has_flag("--record-max-mb") else None
    cmd = [str(REPO / ".venv/bin/facefind"), "up", "--rig", a.rig, "--port", str(port), "--run-dir", str(run_dir),
           "--time-budget", str(budget), "--eval-every", str(a.eval_every), "--live-view-port", str(lv_port),
           *(["--env", a.env] if a.env else []), *(["--record-max-mb", f"{cap:g}"] if cap is not None else [])]
    print(f"soak: {' '.join(cmd)}  ({load()})", flush=True)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    log = open(run_dir.parent / f"{run_dir.name}.up.log", "w")  # noqa: SIM115 - up's output, open for its life
    up = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})
    t0 = time.monotonic()
    rounds, final, rc = 0, {}, None
    try:
        secrets = run_dir / "secrets"
        while not (secrets / "actor.json").exists():
            if up.poll() is not None or time.monotonic() - t0 > 600:
                print(f"soak: up ended (rc {up.returncode}) before writing {secrets}", flush=True)
                return 1
            time.sleep(0.5)
        with bus.open_session("client", connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=60,
                              extra=auth.client_settings("actor", secrets)) as session:
            watch = LearnerWatch(session, a.rig)
            members = bus.Membership(session, a.rig)
            if not members.wait_until(lambda live: "learner" in live, timeout=600):
                print("soak: no learner within 600 s", flush=True)
            attacker = Attacker(session, a.rig, port, lv_port, run_dir)
            while time.monotonic() - t0 < a.attack_until * budget and up.poll() is None:
                rounds += 1
                for name in Attacker.ORDER:
                    if up.poll() is not None:
                        break
                    try:
                        what = getattr(attacker, name)()
                    except Exception as e:  # noqa: BLE001 - an attack that fails to send is reported, not fatal
                        what = f"could not send: {type(e).__name__}: {e}"
                    time.sleep(2.0)  # the learner's next Stats
                    print(f"soak: {time.monotonic() - t0:5.0f} s round {rounds} {name}: {what} | learner "
                          f"{learner_figures(watch.poll())}  ({load()})", flush=True)
                deadline = time.monotonic() + a.pause_s
                while time.monotonic() < deadline and up.poll() is None:
                    time.sleep(0.5)
            attacker.close()
            members.close()
            rc = up.wait(timeout=budget + 300)
            final = watch.poll()
            watch.close()
    finally:
        if up.poll() is None:
            up.terminate()
            up.wait(60)
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    best = max((e["success_rate"] for e in summary.get("evals", [])), default=float("nan"))
    learner = summary.get("children", {}).get("learner", {})
    rec_ok, rec_text = recording_check(run_dir, cap)
    checks = {
        f"success >= {a.success} (best {best:.2f} over {len(summary.get('evals', []))} evals)": best >= a.success,
        f"learner never restarted (restarts {learner.get('restarts')})": learner.get("restarts") == 0,
        f"up exited 0 at its time budget (rc {rc}, reason {summary.get('reason')!r})":
            rc == 0 and "time budget" in str(summary.get("reason")),
        rec_text: rec_ok,
    }
    restarts = {k: v.get("restarts") for k, v in summary.get("children", {}).items() if v.get("restarts")}
    print(f"soak: {rounds} round(s) of attacks; run folder {run_dir}; restarts {restarts or 'none'}  ({load()})")
    print(f"soak: the learner's last stats: {learner_figures(final)}")
    for text, ok in checks.items():
        print(f"soak: {'PASS' if ok else 'FAIL'} {text}")
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
