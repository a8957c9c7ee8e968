"""The `facefind` command. Each subcommand imports what it needs, so `facefind --help` stays instant."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def epsilon_arg(text: str) -> str:
    """argparse type of every --epsilon (actors, the bridge, `facefind up`): linear, apex or a number in [0, 1]."""
    if text in ("apex", "linear"):
        return text
    try:
        if 0.0 <= float(text) <= 1.0:
            return text
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"must be apex, linear or a number in [0, 1], got {text!r}")


def _capture(args) -> int:
    from .capture import CaptureSpec, capture, coverage_table, parse_persons
    from .dataset import load

    spec = CaptureSpec(rig=args.rig, persons=parse_persons(args.persons),
                       variants=tuple(int(v) for v in args.variants.split(",")), fine_tilt=args.fine_tilt,
                       width=args.width, height=args.height, jpeg=args.jpeg)
    path = capture(spec, args.out, workers=args.workers, force=args.force)
    data = load(path)
    print(f"capture: {path} ({data.n_scenes} scenes x {data.grid.size} poses)")
    print(coverage_table(data))
    return 0


def _oracle(args) -> int:
    import numpy as np

    from .envs import make_replay_env
    from .oracle import histogram

    env = make_replay_env(args.dataset)
    w = env.world
    for split in ("train", "eval"):
        ids = w.start_ids(split)
        d = w.dist.reshape(-1)[ids]
        print(f"{split} starts: {len(ids)}, oracle mean steps {d.mean():.3f}, median {np.median(d):.0f}, "
              f"max {d.max()}")
        print("  steps histogram:", histogram(d))
    visible = (w.parts != 0) & ~w.success
    unreachable = visible & (w.dist < 0)
    print(f"visible non-success poses unreachable (parity class without success): {int(unreachable.sum())} "
          f"of {int(visible.sum())}; beyond the 20-step cap: {int((visible & (w.dist > 20)).sum())}")
    return 0


def _up(args) -> int:
    from .up import UpConfig, run

    cfg = UpConfig(rig=args.rig, actors=args.actors, env=args.env or ("mixed" if args.rig == "ptz" else "replay"),
                   persons=args.persons, eval_persons=args.eval_persons, port=args.port, run_dir=args.run_dir,
                   until_success=args.until_success, time_budget=args.time_budget, record=not args.no_record,
                   bridge=not args.no_bridge, learner_args=[x for s in (args.set or []) for x in ("--set", s)],
                   dataset=args.dataset, eval_every=args.eval_every, epsilon=args.epsilon, seed=args.seed)
    return run(cfg)


# Services also run as `facefind <service> ...`: the arguments go to the service unchanged.
SERVICES = {"actor": "services.actor.__main__", "learner": "services.learner.learner",
            "recorder": "services.recorder.__main__", "bridge": "services.ptz_bridge.__main__",
            "camera-emulator": "services.ptz_bridge.simcam", "router": "facefind_common.bus"}


def _alive(args) -> int:
    """Exit 0 when COMPONENT's liveliness token is on the network (compose healthchecks use this)."""
    from . import bus

    component = socket_hostname() if args.component == "auto" else args.component
    with bus.open_session("client", connect=[args.connect]) as session:
        replies = list(session.liveliness().get(bus.alive_key(args.rig, component), timeout=args.timeout))
    alive = any(r.ok is not None for r in replies)
    print(f"{component}: {'alive' if alive else 'not alive'}")
    return 0 if alive else 1


def socket_hostname() -> str:
    import re
    import socket

    return "actor-" + re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:50]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="facefind", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("capture", help="render a rig's pose grid into a capture dataset (MCAP)")
    c.add_argument("--rig", choices=["arm", "ptz"], required=True)
    c.add_argument("--persons", default="0", help="person ids, e.g. 0-9,12 (default 0)")
    c.add_argument("--variants", default="0", help="capture variants, e.g. 0,1 (ptz train/test images)")
    c.add_argument("--out", type=Path, default=None, help="output .mcap (default data/captures/<rig>-<hash>.mcap)")
    c.add_argument("--fine-tilt", action="store_true", help="ptz: the paper's 13pi/8748 tilt step")
    c.add_argument("--width", type=int, default=None)
    c.add_argument("--height", type=int, default=None)
    c.add_argument("--jpeg", action="store_true", help="also store full-resolution JPEG frames")
    c.add_argument("--workers", type=int, default=None, help="processes (default: every core)")
    c.add_argument("--force", action="store_true", help="overwrite an existing file made with other parameters")
    c.set_defaults(func=_capture)

    o = sub.add_parser("oracle", help="BFS optimal steps from every start of a capture")
    o.add_argument("dataset", type=Path)
    o.set_defaults(func=_oracle)
    u = sub.add_parser("up", help="start the whole system on loopback (the embedded default)")
    u.add_argument("--rig", choices=["arm", "ptz"], default="ptz")
    u.add_argument("--actors", type=int, default=2)
    u.add_argument("--env", choices=["mixed", "replay", "sim"], default=None,
                   help="actor envs (default: ptz mixed live-sim + replay, arm replay)")
    u.add_argument("--persons", default="0")
    u.add_argument("--eval-persons", default=None)
    u.add_argument("--port", type=int, default=7447)
    u.add_argument("--run-dir", type=Path, default=None)
    u.add_argument("--until-success", type=float, default=None)
    u.add_argument("--time-budget", type=float, default=None, metavar="SECONDS")
    u.add_argument("--no-record", action="store_true", help="do not start the MCAP recorder")
    u.add_argument("--no-bridge", action="store_true", help="ptz: do not start the camera emulator and bridge")
    u.add_argument("--set", action="append", metavar="KEY=VALUE", help="learner DQNConfig override")
    u.add_argument("--dataset", type=Path, default=None, help="capture for replay actors and the evaluator")
    u.add_argument("--eval-every", type=int, default=5000, help="evaluator: every this many updates")
    u.add_argument("--epsilon", default="linear", type=epsilon_arg,
                   help="actors' exploration: linear (facefind train's schedule, sent by the learner; the default), "
                        "apex (the Ape-X extension: per-actor eps_i = 0.4^(1+7i/(N-1))) or a fixed number")
    u.add_argument("--seed", type=int, default=None,
                   help="seeds the learner (DQNConfig.seed) and the actors (each offsets it by its index); default 0")
    u.set_defaults(func=_up)

    for name in SERVICES:
        sp = sub.add_parser(name, help=f"run the {name} service (arguments pass through; see {name} --help)",
                            add_help=False)
        sp.add_argument("service_args", nargs=argparse.REMAINDER)
        sp.set_defaults(func=lambda a, name=name: _service(name, a.service_args))

    al = sub.add_parser("alive", help="is a component's liveliness token present? (exit 0/1; healthchecks)")
    al.add_argument("component", help="component id, or 'auto' for actor-<hostname>")
    al.add_argument("--rig", choices=["arm", "ptz"], default="ptz")
    al.add_argument("--connect", default="tcp/127.0.0.1:7447")
    al.add_argument("--timeout", type=float, default=3.0)
    al.set_defaults(func=_alive)

    from .replaytool import add_inspect_parser, add_replay_parser
    from .report import add_report_parser

    add_report_parser(sub)
    add_replay_parser(sub)
    add_inspect_parser(sub)

    t = sub.add_parser("train", help="single-process DQN training (the reference loop)")
    t.add_argument("--rig", choices=["arm", "ptz"], default="arm")
    t.add_argument("--env", choices=["replay", "sim"], default="replay", help="replay a capture or render live")
    t.add_argument("--dataset", type=Path, default=None, help="capture .mcap (default: captured on first use)")
    t.add_argument("--persons", default="0", help="training persons, e.g. 0-9")
    t.add_argument("--eval-persons", default=None, help="held-out persons to evaluate on, e.g. 10-14")
    t.add_argument("--total-env-steps", type=int, default=None)
    t.add_argument("--until-success", type=float, default=None, help="stop once an eval reaches this success")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a DQNConfig field")
    t.add_argument("--run-dir", type=Path, default=None)
    t.add_argument("--resume", type=Path, default=None, metavar="RUN_DIR", help="continue a run from its checkpoint")
    t.set_defaults(func=lambda a: __import__("facefind_common.train", fromlist=["run"]).run(a))
    return p


def _service(name: str, argv: list[str]) -> int:
    import importlib

    return int(importlib.import_module(SERVICES[name]).main(argv) or 0)


def main(argv: list[str] | None = None) -> int:
    from .dataset import DatasetError

    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in SERVICES:  # argparse's REMAINDER cannot take a leading option: hand over directly
        return _service(argv[0], argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (DatasetError, FileNotFoundError) as e:
        print(f"facefind {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
