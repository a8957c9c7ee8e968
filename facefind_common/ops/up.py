"""`facefind up`: the embedded default. Starts the whole system on loopback and shows a live status table.

    router (Zenoh, tcp/127.0.0.1:7447) <- learner, actors, evaluator, recorder, [camera emulator + bridge]

Every service is its own process, started with the same command line that compose.yaml runs. The run
folder `runs/<time>/` holds the config, the checkpoint, one log per service and the MCAP recording.
Ctrl-C or SIGTERM stops everything; `--until-success 0.9` or `--time-budget S` stops by itself.

Supervised like Compose's `restart: unless-stopped` (ops/supervise.py, docs/operations.md): a child that dies
is restarted after a back-off (1 s doubling to 30 s); RUN/children.json has every child's pid and restarts,
summary.json the same at the end. Exit status 0 when the run ended as asked (signal, --until-success,
--time-budget); 1 when a child crash-looped (5 restarts within 60 s): the reason names it, with its log tail.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from facefind_common.ops.status import StatusBoard
from facefind_common.ops.supervise import RestartPolicy, Supervisor
from facefind_common.transport import auth, bus
from facefind_common.utils.net import free_port
from facefind_common.utils.procs import service_argv


@dataclass
class UpConfig:
    rig: str = "ptz"
    actors: int = 2
    env: str = "mixed"  # mixed (ptz default: live sim + replay actors), replay, sim
    persons: str = "0"
    eval_persons: str | None = None
    eval_variant: str | None = None  # ptz: the capture variant(s) the evaluator tests on (paper 4.2: the other)
    port: int = 7447
    run_dir: Path | None = None
    until_success: float | None = None
    time_budget: float | None = None
    record: bool = True
    record_max_mb: float = 2048.0  # the recorder's --max-total-mb (docs/recording.md)
    bridge: bool = True  # ptz: the bridge on the emulated camera, collecting as one more actor
    learner_args: list[str] = field(default_factory=list)
    eval_every: int = 5000
    dataset: Path | None = None  # a capture to use instead of rendering the default one
    epsilon: str = "linear"  # actors: linear (train's schedule) | apex (Ape-X per-actor, an extension) | a number
    seed: int | None = None  # the learner's DQNConfig.seed and the actors' --seed (None: their defaults, 0)
    auth: bool = True  # bus credentials in RUN/secrets (docs/security.md); False (--no-auth): the router takes anyone
    restart: RestartPolicy = field(default_factory=RestartPolicy)  # supervision (docs/operations.md)
    camera_ports: tuple[int, int] = (52381, 8080)  # ptz: the emulator's VISCA-over-IP UDP and MJPEG HTTP ports
    live_view_port: int | None = 8765  # the Foxglove live view's WebSocket port (docs/liveview.md); None: off
    augment: str | None = None  # replay actors' --augment (docs/generalisation.md), as typed
    randomise: str | None = None  # live-sim actors' --randomise, as typed


def _actor_envs(cfg: UpConfig) -> list[str]:
    if cfg.env != "mixed":
        return [cfg.env] * cfg.actors
    # Live-sim and replay actors feed one learner: the replay actors are cheap, the live ones are honest.
    return [("sim" if i % 2 else "replay") for i in range(cfg.actors)]


# Live-sim actors, the emulated camera and its bridge render a frame for every step: on 2 cores they took
# ~1 core between them (the live-sim actor alone 2/3 of one) and left the learner ~0.55 of one (ps, 30 s
# into `up`). Niced, they get what the learner, the evaluator and the replay actors leave, and learning per
# wall second is set by the learner.
BACKGROUND_NICE = 10


def background_services(cfg: UpConfig) -> set[str]:
    """The services `up` starts at BACKGROUND_NICE: those whose every step renders a frame."""
    sims = {f"actor-{i}" for i, env in enumerate(_actor_envs(cfg)) if env == "sim"}
    return sims | ({"camera-emulator", "bridge"} if cfg.rig == "ptz" and cfg.bridge else set())


def commands(cfg: UpConfig, run_dir: Path, dataset: Path | None = None,
             eval_dataset: Path | None = None) -> dict[str, list[str]]:
    """name -> argv, the same command lines as compose.yaml (with the router on loopback)."""
    endpoint = f"tcp/127.0.0.1:{cfg.port}"
    c = ["--connect", endpoint]
    rig = ["--rig", cfg.rig]
    data = ["--dataset", str(dataset)] if dataset else []
    secrets = run_dir / "secrets" if cfg.auth else None  # written by run() on first use
    out = {"router": service_argv("services.router", "--listen", endpoint,
                                  *(["-c", str(secrets / "router.json5")] if secrets else []))}
    if cfg.record:
        out["recorder"] = service_argv("services.recorder", *rig, *c, "--out", str(run_dir / "recording"),
                                       "--max-total-mb", f"{cfg.record_max_mb:g}")
    if cfg.live_view_port is not None:  # ws://127.0.0.1:8765 in Foxglove or Lichtblick (docs/liveview.md)
        out["liveview"] = service_argv("services.liveview", *rig, *c, "--port", str(cfg.live_view_port))
    seed = [] if cfg.seed is None else ["--set", f"seed={cfg.seed}"]
    out["learner"] = service_argv("services.learner", *rig, *c, "--run-dir", str(run_dir), *seed, *cfg.learner_args)
    for i, env in enumerate(_actor_envs(cfg)):
        out[f"actor-{i}"] = service_argv("services.actor", *rig, *c, "--env", env, "--persons", cfg.persons,
                                         *(data if env == "replay" else []),
                                         *(["--augment", cfg.augment] if cfg.augment and env == "replay" else []),
                                         *(["--randomise", cfg.randomise] if cfg.randomise and env == "sim"
                                           else []),
                                         "--index", str(i), "--n-actors", str(cfg.actors),
                                         *([] if cfg.seed is None else ["--seed", str(cfg.seed)]),
                                         *(["--epsilon", cfg.epsilon] if cfg.epsilon != "linear" else []))
    eval_data = ["--dataset", str(eval_dataset)] if eval_dataset else data
    out["evaluator"] = service_argv("services.actor", *rig, *c, "--evaluate", "--persons", cfg.persons, *eval_data,
                                    "--eval-every", str(cfg.eval_every),
                                    "--best-dir", str(run_dir / "checkpoint" / "best"),
                                    *(["--eval-persons", cfg.eval_persons] if cfg.eval_persons else []),
                                    *(["--eval-variant", cfg.eval_variant] if cfg.eval_variant else []))
    if cfg.rig == "ptz" and cfg.bridge:
        # The emulated EVI-D70 renders the pybullet ptz scene; 4x faster moves than the real camera.
        # Other ports than the defaults (tests run several systems at once): the emulator's serial and raw TCP
        # VISCA ports are then off, the bridge uses VISCA over IP.
        udp, http = cfg.camera_ports
        ports = ([] if cfg.camera_ports == UpConfig.camera_ports else
                 ["--udp-port", str(udp), "--http-port", str(http), "--tcp-port", "-1", "--serial-port", "-1"])
        camera = ([] if not ports else
                  ["--camera", f"visca-udp://127.0.0.1:{udp}", "--video", f"http://127.0.0.1:{http}/stream.mjpg"])
        out["camera-emulator"] = service_argv("services.camera_emulator", "--persons", cfg.persons,
                                              "--time-scale", "0.25", *ports)
        out["bridge"] = service_argv("services.ptz_bridge", *c, "--mode", "collect", *camera)
    return out


def port_taken(port: int, host: str = "127.0.0.1") -> bool:
    """Something listens on host:port now (the live view's port: another `facefind up` on a shared machine)."""
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the listener will: TIME_WAIT is no owner
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def run(cfg: UpConfig) -> int:
    from facefind_common.envs.capture import parse_persons
    from facefind_common.rl.train import default_capture

    if port_taken(cfg.port):  # say so now, not as a Zenoh timeout after the capture and five router restarts
        print(f"facefind up: error: port {cfg.port} is taken (another facefind up, docker compose up or router?); "
              "stop it or use --port N", file=sys.stderr, flush=True)
        return 2
    run_dir = cfg.run_dir or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    secrets = run_dir / "secrets" if cfg.auth else None
    if secrets is not None and not all((secrets / f"{r}.json").exists() for r in auth.ROLES):
        auth.init_secrets(secrets)  # first use (or a role added since): one identity per role, the router's ACL
    child_env = {auth.ENV: str(secrets or "")}  # "": no auth, whatever the caller's environment says
    # The evaluator (and replay actors) need a capture: render it once, in the foreground, with a progress
    # bar (about a minute or two for one ptz person on 2 cores); later runs re-use it.
    persons = parse_persons(cfg.persons)
    if cfg.eval_persons:
        persons = tuple(dict.fromkeys(persons + parse_persons(cfg.eval_persons)))
    dataset = cfg.dataset or default_capture(cfg.rig, persons)
    # Another variant (the paper's test images) is its own capture of the evaluated persons only.
    eval_dataset = None if cfg.dataset or not cfg.eval_variant else default_capture(
        cfg.rig, parse_persons(cfg.eval_persons or cfg.persons), parse_persons(cfg.eval_variant))
    if cfg.live_view_port is not None and port_taken(cfg.live_view_port):  # say the port it will really be on
        taken, cfg.live_view_port = cfg.live_view_port, free_port()
        print(f"facefind up: port {taken} is taken; the live view goes on port {cfg.live_view_port}", flush=True)
    cmds = commands(cfg, run_dir, dataset, eval_dataset)
    (run_dir / "up.json").write_text(json.dumps({"config": {k: str(v) for k, v in cfg.__dict__.items()},
                                                  "commands": cmds}, indent=2))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    interactive = sys.stdout.isatty()
    events: list[str] = []  # the supervisor's lines, printed below the table
    sup = Supervisor(cfg.restart, log=events.append, state_file=run_dir / "children.json")
    t0 = time.monotonic()
    reason, rc = "stopped (signal)", 0
    try:
        sup.start("router", cmds["router"], run_dir / "logs" / "router.log", env=child_env)
        time.sleep(0.5)
        with bus.open_session("client", connect=[f"tcp/127.0.0.1:{cfg.port}"],
                              extra=auth.client_settings("operator", secrets) if secrets else None) as session:
            board = StatusBoard(session, cfg.rig)
            background = background_services(cfg)
            for name, argv in cmds.items():
                if name != "router":
                    sup.start(name, argv, run_dir / "logs" / f"{name}.log", env=child_env,
                              nice=BACKGROUND_NICE if name in background else 0)
            print(f"facefind up: rig {cfg.rig}, run folder {run_dir}, logs in {run_dir / 'logs'}", flush=True)
            if cfg.live_view_port is not None:
                print(f"facefind up: live view on ws://127.0.0.1:{cfg.live_view_port} (Foxglove or Lichtblick; "
                      "docs/liveview.md)", flush=True)
            shown = 0
            last_render = last_print = -math.inf
            while not stop.wait(0.2):  # a dead child is noticed within 0.2 s; the table redraws every second
                sup.poll()
                board.poll()
                elapsed = time.monotonic() - t0
                if events:
                    print("\n".join(events), flush=True)
                    events.clear()
                    shown = 0  # the table goes below the new lines
                if elapsed - last_render >= 1.0:
                    last_render = elapsed
                    text = board.render(elapsed, sup.restarts())
                    if interactive:
                        sys.stdout.write(("\x1b[F\x1b[2K" * shown) + text + "\n")
                        shown = text.count("\n") + 1
                    elif elapsed - last_print >= 10:
                        print(text, flush=True)
                        last_print = elapsed
                if sup.crash_loop is not None:
                    name, s = sup.crash_loop, sup.services[sup.crash_loop]
                    reason, rc = (f"{name} exited (rc {s.last_rc}) {s.restarts + 1} times, "
                                  f"{len(s.recent)} restarts within {cfg.restart.crash_loop_window_s:.0f} s: "
                                  f"a crash loop; its log:\n{sup.tail(name)}"), 1
                    break
                e = board.last_eval
                if cfg.until_success is not None and e is not None and e.success_rate >= cfg.until_success:
                    reason = f"eval success {e.success_rate:.2f} >= {cfg.until_success} at update {e.iteration}"
                    break
                if cfg.time_budget is not None and elapsed >= cfg.time_budget:
                    reason = f"time budget {cfg.time_budget:.0f} s reached"
                    break
            board.poll()
            summary = {"reason": reason, "exit_status": rc, "wall_s": time.monotonic() - t0,
                       "children": sup.summary(),
                       "evals": [{"iteration": e.iteration, "success_rate": e.success_rate, "avg_steps": e.avg_steps,
                                  "avg_reward": e.avg_reward, "gap": e.optimality_gap, "wall_s": t - t0}
                                 for t, e in board.eval_history]}
            (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            board.close()
    finally:
        # Services first (the learner checkpoints on SIGTERM), the router last; nothing restarts now.
        sup.stop_all(last=("router",), timeout=20)
    where = f"run folder {run_dir}"
    print(f"facefind up: {reason}; {where}" if "\n" not in reason else f"facefind up: {reason}\n({where})", flush=True)
    return rc
