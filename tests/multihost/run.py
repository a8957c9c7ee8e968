"""Learning across three hosts, meshed routers and mutual TLS, through partitions and host restarts.

    make multihost-test        # or: sudo .venv/bin/python tests/multihost/run.py [--out DIR]

Three network namespaces stand for three machines (netns.py: veth pairs, addresses only inside them):

    host A 10.213.1.1            host B 10.213.1.2 / 10.213.2.2       host C 10.213.2.3
    router-a <== tls mesh ==     router-b (connect: router-a)  <==    bridge (connect: router-b)
    learner, recorder,           actor-b0 (replay), actor-b1 (sim)    camera emulator (127.0.0.1)
    evaluator                    observer-b (operator)
    observer-a (operator)

Secrets: `facefind secrets init DIR --tls --host <every router address>`; both routers run on its
router.json5 (which lets routers mesh: auth.MESH), each service host gets only its roles' files. Every
service is started by its own command line (`python -m services.<name>`, `facefind camera-emulator`) in its
namespace, supervised by the Supervisor of `facefind up` (ops/supervise.py): it stands for what restarts
services on a real machine, Compose's `restart: unless-stopped` or systemd's `Restart=always`. The harness
restarts nothing by hand; a fault that needs it fails the test.

Faults, each followed by checks that learning goes on:
1. the A-B link down for --partition-s (30 s), then up: actors on B keep acting on their last weights and
   buffer (bounded, drop-oldest, counted), the learner sees them leave and come back, weights reach C again;
2. B's router SIGKILLed (its supervisor restarts it);
3. every process on C SIGKILLed (the camera emulator and the bridge come back by themselves);
4. host A "restarted": every process on A SIGKILLed at once; the learner resumes from its checkpoint.
At the end: the recording on A is read back (every file, also the one the host restart cut), its membership
events show the partition's gap, every recorded Transitions decodes, and the learner refused nothing as
invalid (its admission's refusals of valid segments it had no use for are reported, not failed).

Figures go to OUT/summary.json (docs/multihost.md quotes them). Exit 0 when everything held, 1 when a check
failed; `multihost-test: SKIPPED: reason` and exit 0 where namespaces cannot be made (not root, no ip netns).
Every namespace it made is removed on the way out, also on failure, Ctrl-C or SIGTERM (and a later run
removes those of a run that was SIGKILLed).
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(HERE), str(ROOT / "tests"), str(ROOT)]

import netns  # noqa: E402

PY = sys.executable
RIG = "ptz"
PORT = 7447
ACTORS = ("actor-b0", "actor-b1")
BRIDGE = "bridge-c"
COLLECTORS = (*ACTORS, BRIDGE)  # everything that feeds the learner
ADMISSION_REASONS = ("not_wanted", "over_quota", "over_total")  # the learner's door: valid but not taken


PARTITION_SETTLE_S = 5.0  # > the 2 s stats period + the 3 s lease: what crossed before the link went down


@dataclass
class Config:
    partition_s: float = 30.0
    learning_starts: int = 300  # the learner's warm-up: updates start after this many transitions
    window_s: float = 15.0  # learner updates/s are measured over this window before and after each fault
    start_deadline_s: float = 240.0  # from the first process to learning everywhere (10+ interpreters, 2 cores)
    heal_deadline_s: float = 120.0
    budget_s: float = 560.0  # the whole run, so that it ends (and cleans up) within 10 minutes whatever the load
    buffer_segments: int = 200  # actor-b0's --buffer-segments: small, so the partition exercises drop-oldest


class Failed(Exception):
    pass


T0 = time.monotonic()


def log(msg: str) -> None:
    print(f"[multihost {time.monotonic() - T0:6.1f}s] {msg}", flush=True)


# ---------------------------------------------------------------------------------------------------------
# What the operators on A and B see (observer.py writes JSON lines)


class Observed:
    """The events of one observer's file, read as it grows."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._partial = ""
        self.stats: dict[str, list[tuple[float, dict]]] = {}
        self.alive: list[tuple[float, str, bool]] = []

    def poll(self) -> None:
        if not self.path.exists():
            return
        with open(self.path) as f:
            f.seek(self._offset)
            text = f.read()
            self._offset = f.tell()
        lines = (self._partial + text).split("\n")
        self._partial = lines.pop()
        for line in lines:
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if e.get("kind") == "stats":
                self.stats.setdefault(e["component"], []).append((e["t"], e["values"]))
            elif e.get("kind") == "alive":
                self.alive.append((e["t"], e["component"], e["joined"]))

    def latest(self, component: str, since: float = 0.0) -> dict | None:
        history = self.stats.get(component, [])
        return history[-1][1] if history and history[-1][0] >= since else None

    def between(self, component: str, t0: float, t1: float) -> list[tuple[float, dict]]:
        return [(t, v) for t, v in self.stats.get(component, []) if t0 <= t <= t1]

    def joined_after(self, component: str, t: float) -> float | None:
        return next((te for te, c, j in self.alive if c == component and j and te >= t), None)

    def left_after(self, component: str, t: float) -> float | None:
        return next((te for te, c, j in self.alive if c == component and not j and te >= t), None)


def rate(history: list[tuple[float, dict]], key: str) -> float | None:
    """d(key)/dt over a stats history (one process incarnation: a counter that fell is a restart)."""
    points = [(t, v[key]) for t, v in history if isinstance(v.get(key), int | float)]
    if len(points) < 2:
        return None
    start = max((i for i in range(1, len(points)) if points[i][1] < points[i - 1][1]), default=0)
    points = points[start:]
    (t0, a), (t1, b) = points[0], points[-1]
    return (b - a) / (t1 - t0) if t1 > t0 else None


# ---------------------------------------------------------------------------------------------------------
# The hosts and their services


@dataclass
class Service:
    host: str
    argv: list[str]
    nice: int = 0


def router_argv(listen: str, config: Path, connect: list[str]) -> list[str]:
    """`python -m services.router` with the router config; `--connect` to peer routers."""
    return [PY, "-m", "services.router", "--listen", listen, "-c", str(config),
            *(x for c in connect for x in ("--connect", c))]


def services(topo: netns.Topology, cfg: Config, work: Path, capture: Path, router_config: Path) -> dict[str, Service]:
    a, b_for_a, b_for_c = topo.address("a", "b"), topo.address("b", "a"), topo.address("b", "c")
    at_a, at_b, at_c = f"tls/{a}:{PORT}", f"tls/{b_for_a}:{PORT}", f"tls/{b_for_c}:{PORT}"
    rig = ["--rig", RIG]
    quiet = ["--progress-every", "10"]
    return {
        "a/router": Service("a", router_argv(f"tls/{a}:{PORT}", router_config, [])),
        "a/learner": Service("a", [PY, "-m", "services.learner", *rig, "--connect", at_a,
                                   "--run-dir", str(work / "a" / "run"),
                                   "--set", f"learning_starts={cfg.learning_starts}",
                                   "--checkpoint-every-s", "10", *quiet]),
        "a/recorder": Service("a", [PY, "-m", "services.recorder", *rig, "--connect", at_a,
                                    "--out", str(work / "a" / "recording"), "--no-mirrors", "--weights-every", "60",
                                    *quiet]),
        "a/evaluator": Service("a", [PY, "-m", "services.actor", *rig, "--connect", at_a, "--evaluate",
                                     "--dataset", str(capture), "--eval-every", "400", "--episodes", "10", *quiet]),
        "a/observer": Service("a", [PY, str(HERE / "observer.py"), "--connect", at_a,
                                    "--out", str(work / "a" / "observed.jsonl")]),
        # B's router listens on both its links (B's namespace has nothing else) and meshes with A's.
        "b/router": Service("b", router_argv(f"tls/0.0.0.0:{PORT}", router_config, [at_a])),
        "b/actor-b0": Service("b", [PY, "-m", "services.actor", *rig, "--connect", at_b, "--env", "replay",
                                    "--dataset", str(capture), "--id", ACTORS[0], "--index", "0", "--n-actors", "2",
                                    "--buffer-segments", str(cfg.buffer_segments), *quiet]),
        "b/actor-b1": Service("b", [PY, "-m", "services.actor", *rig, "--connect", at_b, "--env", "sim",
                                    "--id", ACTORS[1], "--index", "1", "--n-actors", "2", *quiet], nice=10),
        "b/observer": Service("b", [PY, str(HERE / "observer.py"), "--connect", at_b,
                                    "--out", str(work / "b" / "observed.jsonl")]),
        # The camera emulator serves VISCA over IP and MJPEG on C's own loopback; the bridge beside it.
        "c/camera": Service("c", [PY, "-m", "facefind_common.cli", "camera-emulator", "--persons", "0",
                                  "--time-scale", "0.25", "--tcp-port", "-1", "--serial-port", "-1"], nice=10),
        "c/bridge": Service("c", [PY, "-m", "services.ptz_bridge", "--connect", at_c, "--mode", "collect",
                                  "--id", BRIDGE, "--camera", "visca-udp://127.0.0.1:52381",
                                  "--video", "http://127.0.0.1:8080/stream.mjpg", *quiet], nice=10),
    }


# What each service host gets of the secrets folder (docs/security.md, step 4): the CA certificate and its
# roles' files. The routers read the whole folder (users.txt, router.pem/key), as if it lay at the same path
# on both router hosts.
ROLES_OF_HOST = {"a": ("learner", "recorder", "evaluator", "operator"), "b": ("actor", "operator"), "c": ("bridge",)}


def copy_role_files(src: Path, dst: Path, roles: tuple[str, ...]) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    os.chmod(dst, 0o700)
    for name in ["ca.pem", *(f"{r}{ext}" for r in roles for ext in (".json", ".pem", ".key"))]:
        fd = os.open(dst / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write((src / name).read_bytes())


class Harness:
    def __init__(self, cfg: Config, work: Path):
        from facefind_common.ops.supervise import RestartPolicy, Supervisor

        self.cfg = cfg
        self.work = work
        self.topo = netns.Topology()
        # Compose's restart: unless-stopped / systemd Restart=always on each host: 1 s back-off, doubling.
        self.sup = Supervisor(RestartPolicy(), log=lambda m: log(m.replace("facefind up: ", "supervisor: ")),
                              state_file=work / "children.json")
        self.obs = {"a": Observed(work / "a" / "observed.jsonl"), "b": Observed(work / "b" / "observed.jsonl")}
        self.figures: dict = {"load_average_start": os.getloadavg()[0], "faults": {}}
        self._cleaned = False

    # -- set-up ------------------------------------------------------------------------------------------------
    def setup(self) -> dict[str, Service]:
        from synthetic import centred_at, make_capture

        from facefind_common.core.grid import ptz_grid

        for host in netns.HOSTS:
            (self.work / host).mkdir(parents=True, exist_ok=True)
        (self.work / "logs").mkdir(exist_ok=True)
        self.topo.create()
        log(f"namespaces {self.topo.created}; links {netns.LINKS}")
        secrets = self.work / "secrets"
        hosts = [self.topo.address("a", "b"), self.topo.address("b", "a"), self.topo.address("b", "c")]
        init = subprocess.run([PY, "-m", "facefind_common.cli", "secrets", "init", str(secrets), "--tls",
                               *(x for h in (*hosts, "host-a", "host-b") for x in ("--host", h))],
                              capture_output=True, text=True, cwd=ROOT, timeout=120)
        if init.returncode != 0:
            raise Failed(f"facefind secrets init: {init.stderr.strip()}")
        for host, roles in ROLES_OF_HOST.items():
            copy_role_files(secrets, self.work / host / "secrets", roles)
        # A synthetic capture on the real ptz grid: the replay actor and the evaluator load it in a second.
        capture = make_capture(self.work / "ptz-synthetic.mcap", ptz_grid(), centred_at((13, 20), scale=0.05))
        self.figures["actor_b0_buffer_segments"] = self.cfg.buffer_segments
        return services(self.topo, self.cfg, self.work, capture, secrets / "router.json5")

    def start(self, table: dict[str, Service]) -> None:
        for name, s in table.items():
            env = {"FACEFIND_SECRETS": str(self.work / s.host / "secrets"), "PYTHONPATH": str(ROOT),
                   "OMP_NUM_THREADS": "1"}
            self.sup.start(name, [*self.topo.exec_prefix(s.host), *s.argv],
                           self.work / "logs" / f"{name.replace('/', '-')}.log", env=env, nice=s.nice)
        log(f"started {len(table)} services: {', '.join(table)}")

    # -- waiting, with supervision going on -------------------------------------------------------------------
    def tick(self) -> None:
        self.sup.poll()
        if self.sup.crash_loop is not None:
            raise Failed(f"{self.sup.crash_loop} crash-looped; its log:\n{self.sup.tail(self.sup.crash_loop)}")
        for o in self.obs.values():
            o.poll()

    def wait(self, what: str, deadline_s: float, probe, every_s: float = 0.25):
        budget_end = T0 + self.cfg.budget_s
        end = min(time.monotonic() + deadline_s, budget_end)
        while True:
            self.tick()
            value = probe()
            if value:
                return value
            if time.monotonic() > end:
                why = f"the run's {self.cfg.budget_s:.0f} s budget" if end == budget_end else f"{deadline_s:.0f} s"
                raise Failed(f"timed out ({why}) waiting for {what}")
            time.sleep(every_s)

    def hold(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        if end > T0 + self.cfg.budget_s:
            raise Failed(f"the run's {self.cfg.budget_s:.0f} s budget would be spent before the next step")
        while time.monotonic() < end:
            self.tick()
            time.sleep(0.25)

    # -- probes -------------------------------------------------------------------------------------------------
    def learner(self, since: float = 0.0) -> dict | None:
        return self.obs["a"].latest("learner", since)

    def updates(self) -> int:
        v = self.learner()
        return int(v["updates"]) if v else -1

    def learner_sees(self, components, since: float) -> bool:
        v = self.learner(since)
        return bool(v) and set(components) <= set(str(v.get("actors", "")).split(","))

    def updates_per_s(self, t0: float, t1: float) -> float | None:
        r = rate(self.obs["a"].between("learner", t0, t1), "updates")
        return None if r is None else round(r, 2)

    def learning_on(self, after: int, since: float, by: int = 20) -> bool:
        v = self.learner(since)
        return bool(v) and int(v["updates"]) >= after + by

    def weights_at(self, component: str, since: float = 0.0) -> int:
        v = self.obs["b"].latest(component, since)
        return int(v.get("weights_version", -1)) if v else -1

    # -- phases -------------------------------------------------------------------------------------------------
    def wait_for_learning(self) -> None:
        t = time.time()
        self.wait("the learner updating, with both actors and the bridge feeding it", self.cfg.start_deadline_s,
                  lambda: self.updates() >= 50 and self.learner_sees(COLLECTORS, t))
        self.wait("weights on every collector (B's actors, C's bridge)", 60,
                  lambda: all(self.weights_at(c) >= 0 for c in COLLECTORS))
        self.figures["learning_everywhere_s"] = round(time.monotonic() - T0, 1)
        log(f"learning: update {self.updates()}, collectors {COLLECTORS} live on A, weights on all of them")
        self.hold(self.cfg.window_s)

    def rates_around(self, t_fault: float, t_healed: float) -> dict:
        before = self.updates_per_s(t_fault - self.cfg.window_s, t_fault)
        self.hold(self.cfg.window_s)
        after = self.updates_per_s(t_healed, t_healed + self.cfg.window_s + 1)
        return {"updates_per_s_before": before, "updates_per_s_after": after}

    def partition(self) -> dict:
        cfg, ob, oa = self.cfg, self.obs["b"], self.obs["a"]
        start = {c: ob.latest(c) for c in ACTORS}
        version0 = {c: self.weights_at(c) for c in COLLECTORS}
        rss0 = self.rss_mb("b/actor-b0")
        t_down = time.time()
        self.topo.set_link("a", "b", up=False)
        log(f"fault 1: A-B link down for {cfg.partition_s:.0f} s (weights at {version0})")
        self.hold(cfg.partition_s)
        t_up = time.time()
        during = {c: ob.between(c, t_down, t_up) for c in COLLECTORS}
        rss1 = self.rss_mb("b/actor-b0")
        self.topo.set_link("a", "b", up=True)
        log("fault 1: A-B link up")
        f: dict = {"partition_s": round(t_up - t_down, 1), "t_down": t_down, "t_up": t_up,
                   "actor_b0_rss_mb": [rss0, rss1], "updates_per_s_during": self.updates_per_s(t_down, t_up)}
        # The learner noticed: every collector left (B's lease ran out on A), so the recording has the gap.
        left = {c: oa.left_after(c, t_down) for c in COLLECTORS}
        if not all(t is not None and t < t_up for t in left.values()):
            raise Failed(f"the learner's host did not see every collector leave during the partition: {left}")
        f["membership_lost_after_s"] = round(max(left.values()) - t_down, 2)
        for c in ACTORS:
            history = during[c]
            if len(history) < 3:
                raise Failed(f"{c}: only {len(history)} stats during the partition (observer on B)")
            end = history[-1][1]
            acted = end["env_steps"] - start[c]["env_steps"]
            if acted <= 0:
                raise Failed(f"{c} stopped acting during the partition (env_steps {start[c]['env_steps']} -> "
                             f"{end['env_steps']})")
            # Its last weights: one version from a few seconds in (weights already on the wire at t_down, and
            # the stats lagging by their period, may still land just after the link goes down; nothing later).
            settled = {v.get("weights_version") for ts, v in history if ts >= t_down + PARTITION_SETTLE_S}
            if len(settled) != 1 or min(settled) < version0[c]:
                raise Failed(f"{c} changed weights during the partition: {sorted(settled)} (had {version0[c]})")
            buffered = max(int(v.get("buffered_segments", 0)) for _, v in history)
            bound = self.figures["actor_b0_buffer_segments"] if c == ACTORS[0] else 2000
            if buffered > bound:
                raise Failed(f"{c} buffered {buffered} segments, more than its bound {bound}")
            if any(v.get("learner_present") for _, v in history[-3:]):
                raise Failed(f"{c} still thought the learner present at the end of the partition")
            dropped = int(end.get("dropped_segments", 0)) - int(start[c].get("dropped_segments", 0))
            f[c] = {"env_steps_per_s": round(acted / cfg.partition_s, 1), "weights_version": version0[c],
                    "buffered_segments_max": buffered, "dropped_segments": dropped,
                    "dropped_segments_per_s": round(dropped / cfg.partition_s, 2),
                    "published_segments_during": int(end["published_segments"]) - int(start[c]["published_segments"])}
        # Heal: membership back on A, buffers flushed, weights reach C, learning on.
        u_up = self.updates()
        healed = self.heal_times(t_up, u_up, version0, flush=ACTORS)
        f.update(healed)
        f.update(self.rates_around(t_down, t_up + healed["heal_s"]))
        log(f"fault 1 healed: {healed}")
        return f

    def heal_times(self, t0: float, updates0: int, version0: dict | None, rejoin=COLLECTORS, flush=()) -> dict:
        """Waits until `rejoin` are back in A's membership and hold newer weights than `version0` (None: no
        such check), `flush` have emptied their buffers, and the learner is updating again; the time each
        took after t0."""
        oa, ob, out = self.obs["a"], self.obs["b"], {}

        def back_on_a():
            times = [oa.joined_after(c, t0) for c in rejoin]
            return max(times) if all(times) else None

        t = self.wait(f"{', '.join(rejoin)} back in A's membership", self.cfg.heal_deadline_s, back_on_a)
        out["membership_back_s"] = round(t - t0, 2)
        for c in flush:
            def flushed(c=c):
                v = ob.latest(c, time.time() - 3)
                return v is not None and v.get("learner_present") and int(v.get("buffered_segments", 1)) == 0
            self.wait(f"{c} to flush its buffer", self.cfg.heal_deadline_s, flushed)
            out[f"{c}_flushed_s"] = round(time.time() - t0, 2)

        for c in rejoin if version0 is not None else ():
            self.wait(f"newer weights on {c}", self.cfg.heal_deadline_s,
                      lambda c=c: self.weights_at(c, t0) > version0.get(c, -1))
            out[f"weights_{c}_s"] = round(time.time() - t0, 2)
        self.wait("the learner updating again", self.cfg.heal_deadline_s, lambda: self.learning_on(updates0, t0))
        out["learning_on_s"] = round(time.time() - t0, 2)
        out["heal_s"] = max(v for k, v in out.items() if k.endswith("_s"))
        return out

    def kill_router_b(self) -> dict:
        child = self.sup.services["b/router"].child
        if child is None:
            raise Failed("B's router is not running")
        version0 = {c: self.weights_at(c) for c in COLLECTORS}
        u0 = self.updates()
        t_kill = time.time()
        os.kill(child.proc.pid, signal.SIGKILL)
        log(f"fault 2: SIGKILL to B's router (pid {child.proc.pid})")
        self.wait("B's router restarted by its supervisor", 30,
                  lambda: self.sup.services["b/router"].child is not None and self.sup.services["b/router"].restarts)
        f = {"router_restarted_s": round(time.time() - t_kill, 2)}
        f.update(self.heal_times(t_kill, u0, version0, flush=ACTORS))
        f.update(self.rates_around(t_kill, t_kill + f["heal_s"]))
        log(f"fault 2 healed: {f}")
        return f

    def kill_host_c(self) -> dict:
        version0 = {c: self.weights_at(c) for c in COLLECTORS}
        version0[BRIDGE] = -1  # a new bridge process starts without weights: any version is "newer"
        u0 = self.updates()
        before = {n: self.sup.services[n].restarts for n in ("c/camera", "c/bridge")}
        t_kill = time.time()
        n = netns.kill_inside(self.topo.ns("c"))
        log(f"fault 3: SIGKILL to every process on host C ({n})")
        self.wait("C's camera emulator and bridge restarted by their supervisor", 30,
                  lambda: all(self.sup.services[k].restarts > r and self.sup.services[k].child
                              for k, r in before.items()))
        f = {"processes_killed": n, "restarted_s": round(time.time() - t_kill, 2)}

        def bridge_collecting():
            v = self.obs["b"].latest(BRIDGE, t_kill)
            return v is not None and int(v.get("published_segments", 0)) > 0 and int(v.get("weights_version", -1)) >= 0
        f.update(self.heal_times(t_kill, u0, version0, rejoin=(BRIDGE,)))
        self.wait("the restarted bridge publishing experience", self.cfg.heal_deadline_s, bridge_collecting)
        f["bridge_collecting_s"] = round(time.time() - t_kill, 2)
        f["heal_s"] = max(f["heal_s"], f["bridge_collecting_s"])
        f.update(self.rates_around(t_kill, t_kill + f["heal_s"]))
        log(f"fault 3 healed: {f}")
        return f

    def restart_host_a(self) -> dict:
        from facefind_common.rl.checkpoint import checkpoint_path

        ckpt = checkpoint_path(self.work / "a" / "run" / "checkpoint")
        self.wait("a learner checkpoint on A", 30, ckpt.is_file)
        run0 = (self.learner() or {}).get("run", "")
        u0 = self.updates()
        log_path = self.work / "logs" / "a-learner.log"
        resumed0 = log_path.read_text().count("resumed")
        t_kill = time.time()
        n = netns.kill_inside(self.topo.ns("a"))
        log(f"fault 4: host A restarted: SIGKILL to its {n} processes at update {u0} (run {run0})")

        def resumed_line():
            lines = [x for x in log_path.read_text().splitlines() if "resumed" in x]
            return lines[resumed0] if len(lines) > resumed0 else None
        line = self.wait("the learner's 'resumed ... at update N'", self.cfg.heal_deadline_s, resumed_line)
        at = int(re.search(r"at update (\d+)", line).group(1))
        if at <= 0:
            raise Failed(f"the learner resumed at update {at}: {line}")
        f = {"processes_killed": n, "resumed_at_update": at, "updates_lost": u0 - at,
             "learner_resumed_s": round(time.time() - t_kill, 2)}

        def new_run_everywhere():
            v = self.learner(t_kill)
            if not v or v.get("run") == run0:
                return False
            return all((self.obs["b"].latest(c, t_kill) or {}).get("weights_run") == v["run"] for c in COLLECTORS)
        # The resumed run's weights replace any version the collectors held: checked by run id below.
        f.update(self.heal_times(t_kill, at, None, flush=ACTORS))
        self.wait("the resumed learner's run on every collector", self.cfg.heal_deadline_s, new_run_everywhere)
        f["new_run_everywhere_s"] = round(time.time() - t_kill, 2)
        f["run"] = (self.learner() or {}).get("run")
        f["heal_s"] = max(f["heal_s"], f["new_run_everywhere_s"])
        f.update(self.rates_around(t_kill, t_kill + f["heal_s"]))
        log(f"fault 4 healed: {f}")
        return f

    def rss_mb(self, name: str) -> float | None:
        child = self.sup.services[name].child
        try:
            status = Path(f"/proc/{child.proc.pid}/status").read_text()
        except (AttributeError, OSError):
            return None
        m = re.search(r"VmRSS:\s+(\d+) kB", status)
        return round(int(m.group(1)) / 1024, 1) if m else None

    # -- the end --------------------------------------------------------------------------------------------------
    def final_checks(self, t_partition: tuple[float, float]) -> None:
        self.tick()
        dead = [n for n, s in self.sup.services.items() if s.child is None or not s.child.alive]
        if dead:
            raise Failed(f"not running at the end: {dead}")
        v = self.learner() or {}
        refused = {k: x for k, x in v.items() if k.startswith(("refused/", "wire/rejected")) and x}
        # The learner's admission (more than it can use: a flushed buffer after a heal) refuses whole, valid
        # segments; anything else refused is experience that was wrong on arrival, which must not happen.
        admission = {k: x for k, x in refused.items() if k.split("/", 1)[1] in ADMISSION_REASONS}
        self.figures["learner_refused_by_admission"] = admission
        bad = {k: x for k, x in refused.items() if k not in admission}
        if bad:
            raise Failed(f"the learner refused experience as invalid: {bad}")
        self.figures["restarts"] = self.sup.restarts()
        self.figures["learner_final"] = {k: v.get(k) for k in ("updates", "inserted", "replay_size", "run")}
        self.sup.stop(["a/recorder"], timeout=20)  # finishes its file; the others keep running meanwhile
        self.figures["recording"] = read_recording(self.work / "a" / "recording", t_partition)

    def cleanup(self) -> None:
        if self._cleaned:
            return
        self._cleaned = True
        try:
            self.sup.stop_all(last=("a/router", "b/router"), timeout=15)
        finally:
            removed = self.topo.remove()
            left = [ns for ns in netns.list_namespaces() if ns in removed]
            log(f"removed namespaces {removed}" + (f"; STILL THERE: {left}" if left else ""))


def read_recording(folder: Path, t_partition: tuple[float, float]) -> dict:
    """Every file of the recording, also the one a host restart cut: each message readable, every
    Transitions decodes, and the membership events show the partition's leave and join."""
    from facefind_common.recording import mcaplog
    from facefind_common.transport import bus, wire

    files = sorted(folder.glob("*.mcap"))
    if len(files) < 2:
        raise Failed(f"expected two recording files (before and after host A's restart): {files}")
    out = {"files": len(files), "messages": 0, "transitions": 0, "unfinished_files": 0}
    membership: list[tuple[float, str, str]] = []
    per_actor_in_partition: dict[str, int] = {}
    topic = bus.membership_topic(RIG)
    t_down, t_up = t_partition
    for f in files:
        scan = mcaplog.Scan(f)
        for _, channel, m in scan:
            out["messages"] += 1
            if channel.topic == topic:
                e = json.loads(bytes(m.data))
                membership.append((m.log_time / 1e9, e["component"], e["event"]))
            elif "/transitions/" in channel.topic:
                msg = wire.decode(bytes(m.data), expect=wire.Transitions)  # raises on anything corrupt
                out["transitions"] += msg.n_steps
                if t_down <= m.log_time / 1e9 <= t_up:
                    per_actor_in_partition[msg.actor] = per_actor_in_partition.get(msg.actor, 0) + msg.n_steps
        out["unfinished_files"] += not scan.finished
        if scan.error and scan.finished:
            raise Failed(f"{f.name}: {scan.error}")
    for c in COLLECTORS:
        left = [t for t, comp, ev in membership if comp == c and ev == "leave" and t_down <= t <= t_up]
        back = [t for t, comp, ev in membership if comp == c and ev == "join" and t >= t_up]
        if not left or not back:
            raise Failed(f"the recording's membership has no gap for {c} around the partition "
                         f"(leave {left[:1]}, join after {back[:1]})")
    out["membership_events"] = len(membership)
    out["transitions_recorded_during_partition"] = per_actor_in_partition
    out["gap_s"] = {c: round(min(t for t, comp, ev in membership if comp == c and ev == "join" and t >= t_up)
                             - min(t for t, comp, ev in membership if comp == c and ev == "leave" and t >= t_down), 2)
                    for c in COLLECTORS}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tests/multihost/run.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "multihost-test")
    p.add_argument("--partition-s", type=float, default=Config.partition_s)
    p.add_argument("--buffer-segments", type=int, default=Config.buffer_segments,
                   help="actor-b0's buffer bound (actor-b1 keeps the default 2000)")
    args = p.parse_args(argv)
    reason = netns.probe()
    if reason:
        print(f"multihost-test: SKIPPED: {reason}", flush=True)
        return 0
    stale = netns.remove_stale()
    if stale:
        log(f"removed namespaces left by an earlier run: {stale}")
    os.chdir(ROOT)
    work = args.out.resolve()
    if work.exists():
        subprocess.run(["rm", "-rf", str(work)], check=True)
    work.mkdir(parents=True)
    cfg = Config(partition_s=args.partition_s, buffer_segments=args.buffer_segments)
    h = Harness(cfg, work)
    atexit.register(h.cleanup)

    def on_signal(sig, _frame):
        raise KeyboardInterrupt(f"signal {sig}")
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, on_signal)
    ok = False
    try:
        table = h.setup()
        h.start(table)
        h.wait_for_learning()
        h.figures["baseline_updates_per_s"] = h.updates_per_s(time.time() - cfg.window_s, time.time())
        t_down = time.time()
        h.figures["faults"]["partition"] = h.partition()
        t_partition = (t_down, t_down + h.figures["faults"]["partition"]["partition_s"])
        h.figures["faults"]["router_b_killed"] = h.kill_router_b()
        h.figures["faults"]["host_c_killed"] = h.kill_host_c()
        h.figures["faults"]["host_a_restarted"] = h.restart_host_a()
        h.final_checks(t_partition)
        ok = True
    except (Failed, netns.NetnsError, subprocess.TimeoutExpired) as e:
        print(f"multihost-test: FAILED: {e}", flush=True)
    except KeyboardInterrupt as e:
        print(f"multihost-test: INTERRUPTED ({e})", flush=True)
    finally:
        h.cleanup()
    h.figures.update({"passed": ok, "total_s": round(time.monotonic() - T0, 1),
                      "load_average_end": os.getloadavg()[0], "cores": os.cpu_count()})
    (work / "summary.json").write_text(json.dumps(h.figures, indent=2))
    print(json.dumps(h.figures), flush=True)
    print(f"multihost-test: {'PASSED' if ok else 'FAILED'} in {h.figures['total_s']} s (logs and summary in {work})",
          flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
