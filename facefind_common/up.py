"""`facefind up`: the embedded default. Starts the whole system on loopback and shows a live status table.

    router (Zenoh, tcp/127.0.0.1:7447) <- learner, actors, evaluator, recorder, [camera emulator + bridge]

Every service is its own process, started with the same command line that compose.yaml runs. The run
folder `runs/<time>/` holds the config, the checkpoint, one log per service and the MCAP recording.
Ctrl-C or SIGTERM stops everything; `--until-success 0.9` or `--time-budget S` stops by itself.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import bus, wire
from .procs import Child, service_argv, stop_all


@dataclass
class UpConfig:
    rig: str = "ptz"
    actors: int = 2
    env: str = "mixed"  # mixed (ptz default: live sim + replay actors), replay, sim
    persons: str = "0"
    eval_persons: str | None = None
    port: int = 7447
    run_dir: Path | None = None
    until_success: float | None = None
    time_budget: float | None = None
    record: bool = True
    bridge: bool = True  # ptz: the bridge on the emulated camera, collecting as one more actor
    learner_args: list[str] = field(default_factory=list)
    eval_every: int = 5000
    dataset: Path | None = None  # a capture to use instead of rendering the default one
    epsilon: str = "linear"  # actors: linear (train's schedule) | apex (Ape-X per-actor, an extension) | a number
    seed: int | None = None  # the learner's DQNConfig.seed and the actors' --seed (None: their defaults, 0)


def _actor_envs(cfg: UpConfig) -> list[str]:
    if cfg.env != "mixed":
        return [cfg.env] * cfg.actors
    # Live-sim and replay actors feed one learner: the replay actors are cheap, the live ones are honest.
    return [("sim" if i % 2 else "replay") for i in range(cfg.actors)]


def commands(cfg: UpConfig, run_dir: Path, dataset: Path | None = None) -> dict[str, list[str]]:
    """name -> argv, the same command lines as compose.yaml (with the router on loopback)."""
    endpoint = f"tcp/127.0.0.1:{cfg.port}"
    c = ["--connect", endpoint]
    rig = ["--rig", cfg.rig]
    data = ["--dataset", str(dataset)] if dataset else []
    out = {"router": service_argv("facefind_common.bus", "router", "--listen", endpoint)}
    if cfg.record:
        out["recorder"] = service_argv("services.recorder", *rig, *c, "--out", str(run_dir / "recording"))
    seed = [] if cfg.seed is None else ["--set", f"seed={cfg.seed}"]
    out["learner"] = service_argv("services.learner", *rig, *c, "--run-dir", str(run_dir), *seed, *cfg.learner_args)
    for i, env in enumerate(_actor_envs(cfg)):
        out[f"actor-{i}"] = service_argv("services.actor", *rig, *c, "--env", env, "--persons", cfg.persons,
                                         *(data if env == "replay" else []),
                                         "--index", str(i), "--n-actors", str(cfg.actors),
                                         *([] if cfg.seed is None else ["--seed", str(cfg.seed)]),
                                         *(["--epsilon", cfg.epsilon] if cfg.epsilon != "linear" else []))
    out["evaluator"] = service_argv("services.actor", *rig, *c, "--evaluate", "--persons", cfg.persons, *data,
                                    "--eval-every", str(cfg.eval_every),
                                    "--best-dir", str(run_dir / "checkpoint" / "best"),
                                    *(["--eval-persons", cfg.eval_persons] if cfg.eval_persons else []))
    if cfg.rig == "ptz" and cfg.bridge:
        # The emulated EVI-D70 renders the pybullet ptz scene; 4x faster moves than the real camera.
        out["camera-emulator"] = service_argv("services.ptz_bridge.simcam", "--persons", cfg.persons,
                                              "--time-scale", "0.25")
        out["bridge"] = service_argv("services.ptz_bridge", *c, "--mode", "collect")
    return out


class StatusBoard:
    """Listens to stats, eval and liveliness and renders one table."""

    def __init__(self, session, rig: str):
        self.counter = wire.DecodeCounter()
        self.stats = bus.Inbox(session, bus.stats_key(rig), capacity=1024, expect=wire.Stats, counter=self.counter)
        self.evals = bus.Inbox(session, bus.eval_key(rig), capacity=64, expect=wire.EvalResult, counter=self.counter)
        self.members = bus.Membership(session, rig)
        self.latest: dict[str, dict] = {}
        self.last_eval: wire.EvalResult | None = None
        self.eval_history: list[tuple[float, wire.EvalResult]] = []  # (monotonic time seen, result)

    def poll(self) -> None:
        for m in self.stats.drain():
            self.latest[m.component] = m.values
        for e in self.evals.drain():
            self.last_eval = e
            self.eval_history.append((time.monotonic(), e))

    def render(self, elapsed: float) -> str:
        live = self.members.live
        lines = [f"facefind up  {elapsed:6.0f} s   live: {', '.join(sorted(live)) or '-'}",
                 f"{'component':<16}{'rate':>12}{'epsilon':>9}{'weights':>9}{'staleness':>10}  note"]
        learner = self.latest.get("learner", {})
        lines.append(f"{'learner':<16}{learner.get('updates_per_s', 0):>8.0f} u/s{'':>9}"
                     f"{learner.get('updates', 0):>9}{learner.get('staleness', 0):>10.0f}  "
                     f"replay {learner.get('replay_size', 0)}  ratio {learner.get('replay_ratio', 0):.1f}  "
                     f"loss {learner.get('loss', float('nan')):.4f}")
        for name in sorted(k for k in self.latest if k.startswith(("actor", "bridge"))):
            v = self.latest[name]
            stale = learner.get("updates", 0) - v.get("weights_version", 0)
            lines.append(f"{name:<16}{v.get('env_steps_per_s', 0):>8.0f} st/s{v.get('epsilon', 0):>9.3f}"
                         f"{v.get('weights_version', -1):>9}{stale:>10}  episodes {v.get('episodes', 0)}"
                         + ("" if name in live else "  (gone)"))
        rec = self.latest.get("recorder")
        if rec:
            lines.append(f"{'recorder':<16}{rec.get('written_per_s', 0):>8.0f} m/s  dropped {rec.get('dropped', 0)}")
        e = self.last_eval
        lines.append("eval: none yet" if e is None else
                     f"eval @ {e.iteration}: success {e.success_rate:.2f}  steps {e.avg_steps:.2f}  "
                     f"reward {e.avg_reward:.2f}  gap {e.optimality_gap:.2f}")
        return "\n".join(lines)

    def close(self) -> None:
        for x in (self.stats, self.evals, self.members):
            x.close()


def run(cfg: UpConfig) -> int:
    from .capture import parse_persons
    from .train import default_capture

    run_dir = cfg.run_dir or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    # The evaluator (and replay actors) need a capture: render it once, in the foreground, with a progress
    # bar (about a minute or two for one ptz person on 2 cores); later runs re-use it.
    persons = parse_persons(cfg.persons)
    if cfg.eval_persons:
        persons = tuple(dict.fromkeys(persons + parse_persons(cfg.eval_persons)))
    dataset = cfg.dataset or default_capture(cfg.rig, persons)
    cmds = commands(cfg, run_dir, dataset)
    (run_dir / "up.json").write_text(json.dumps({"config": {k: str(v) for k, v in cfg.__dict__.items()},
                                                  "commands": cmds}, indent=2))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    children: list[Child] = []
    interactive = sys.stdout.isatty()
    t0 = time.monotonic()
    reason = "stopped"
    try:
        children.append(Child("router", cmds["router"], run_dir / "logs" / "router.log"))
        time.sleep(0.5)
        with bus.open_session("client", connect=[f"tcp/127.0.0.1:{cfg.port}"]) as session:
            board = StatusBoard(session, cfg.rig)
            for name, argv in cmds.items():
                if name != "router":
                    children.append(Child(name, argv, run_dir / "logs" / f"{name}.log"))
            print(f"facefind up: rig {cfg.rig}, run folder {run_dir}, logs in {run_dir / 'logs'}", flush=True)
            shown = 0
            last_print = 0.0
            while not stop.wait(1.0):
                board.poll()
                elapsed = time.monotonic() - t0
                text = board.render(elapsed)
                if interactive:
                    sys.stdout.write(("\x1b[F\x1b[2K" * shown) + text + "\n")
                    shown = text.count("\n") + 1
                elif elapsed - last_print >= 10:
                    print(text, flush=True)
                    last_print = elapsed
                dead = [c for c in children if not c.alive]
                if any(c.name in ("router", "learner") for c in dead):
                    reason = f"{dead[0].name} exited (rc {dead[0].proc.returncode}); its log:\n{dead[0].tail()}"
                    break
                e = board.last_eval
                if cfg.until_success is not None and e is not None and e.success_rate >= cfg.until_success:
                    reason = f"eval success {e.success_rate:.2f} >= {cfg.until_success} at update {e.iteration}"
                    break
                if cfg.time_budget is not None and elapsed >= cfg.time_budget:
                    reason = f"time budget {cfg.time_budget:.0f} s reached"
                    break
            board.poll()
            summary = {"reason": reason, "wall_s": time.monotonic() - t0,
                       "evals": [{"iteration": e.iteration, "success_rate": e.success_rate, "avg_steps": e.avg_steps,
                                  "avg_reward": e.avg_reward, "gap": e.optimality_gap, "wall_s": t - t0}
                                 for t, e in board.eval_history]}
            (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            board.close()
    finally:
        # Services first (the learner checkpoints on SIGTERM), the router last.
        stop_all([c for c in children if c.name != "router"], timeout=20)
        stop_all([c for c in children if c.name == "router"], timeout=5)
    print(f"facefind up: {reason}; run folder {run_dir}")
    return 0
