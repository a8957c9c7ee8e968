"""The `facefind` command. Each subcommand imports what it needs, so `facefind --help` stays instant."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from facefind_common.rl import args as rl_args
from facefind_common.utils import cliargs


def _capture(args) -> int:
    if args.photo is not None:  # a real photo or panorama instead of the sim (envs/photo.py)
        from facefind_common.envs.photo import run_capture

        return run_capture(args)
    from facefind_common.envs.capture import CaptureSpec, capture, coverage_table, parse_persons
    from facefind_common.envs.dataset import load

    spec = CaptureSpec(rig=args.rig, persons=parse_persons(args.persons),
                       variants=tuple(int(v) for v in args.variants.split(",")), fine_tilt=args.fine_tilt,
                       width=args.width, height=args.height, jpeg=args.jpeg, randomise=args.randomise,
                       seed=args.seed)
    path = capture(spec, args.out, workers=args.workers, force=args.force)
    data = load(path)
    print(f"capture: {path} ({data.n_scenes} scenes x {data.grid.size} poses)")
    print(coverage_table(data))
    return 0


def _oracle(args) -> int:
    import numpy as np

    from facefind_common.core.oracle import histogram
    from facefind_common.envs.env import make_replay_env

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
    from facefind_common.ops.up import UpConfig, run

    cfg = UpConfig(rig=args.rig, actors=args.actors, env=args.env or ("mixed" if args.rig == "ptz" else "replay"),
                   persons=args.persons, eval_persons=args.eval_persons, port=args.port, run_dir=args.run_dir,
                   eval_variant=args.eval_variant,
                   until_success=args.until_success, time_budget=args.time_budget, record=not args.no_record,
                   bridge=not args.no_bridge, learner_args=[x for s in (args.set or []) for x in ("--set", s)]
                   + (["--init", args.init] if args.init else []),
                   dataset=args.dataset, eval_every=args.eval_every, epsilon=args.epsilon, seed=args.seed,
                   auth=not args.no_auth, live_view_port=None if args.no_live_view else args.live_view_port,
                   augment=args.augment, randomise=args.randomise, record_max_mb=args.record_max_mb)
    return run(cfg)


# Services also run as `facefind <service> ...`: the arguments go to the service unchanged.
SERVICES = {"actor": "services.actor.__main__", "learner": "services.learner.learner",
            "recorder": "services.recorder.__main__", "bridge": "services.ptz_bridge.__main__",
            "camera-emulator": "services.camera_emulator.simcam", "router": "services.router.__main__",
            "liveview": "services.liveview.__main__"}


def _alive(args) -> int:
    """Exit 0 when COMPONENT's liveliness token is on the network (compose healthchecks use this)."""
    from facefind_common.ops.operator import ConnectProblem, open_operator_session
    from facefind_common.transport import bus
    from facefind_common.utils.net import socket_hostname

    component = socket_hostname() if args.component == "auto" else args.component
    try:  # credentials: $FACEFIND_SECRETS, else the running `facefind up`'s or Compose's (ops/operator.py)
        session = open_operator_session(args.connect)
    except ConnectProblem as e:
        print(f"facefind alive: {e}", file=sys.stderr)
        return 1
    with session:
        replies = list(session.liveliness().get(bus.alive_key(args.rig, component), timeout=args.timeout))
    alive = any(r.ok is not None for r in replies)
    print(f"{component}: {'alive' if alive else 'not alive'}")
    return 0 if alive else 1


def _secrets_init(args) -> int:
    """Writes the bus credentials (one identity per role) and the router's auth + access-control config."""
    from facefind_common.transport.auth import SecretsError, init_secrets

    try:
        written = init_secrets(args.dir, tls=args.tls, force=args.force, hosts=args.host)
    except (SecretsError, OSError) as e:
        print(f"facefind secrets init: error: {e}", file=sys.stderr)
        return 2
    print(f"facefind secrets init: {args.dir} ({len(written)} files written, 0600; existing credentials "
          f"{'regenerated' if args.force else 'kept'})\n  router: python -m services.router -c "
          f"{args.dir / 'router.json5'} --listen {'tls' if args.tls else 'tcp'}/127.0.0.1:7447\n"
          f"  services: FACEFIND_SECRETS={args.dir}")
    return 0


def _checked_text(parse):
    """argparse type that checks TEXT with parse (one clear error at the command line) and keeps the text,
    for flags `facefind up` hands on to its services unchanged."""
    def check(text: str) -> str:
        parse(text)
        return text
    check.__name__ = getattr(parse, "__name__", "value")
    return check


def build_parser() -> argparse.ArgumentParser:
    from facefind_common.envs.augment import augment_arg  # the generalisation flags (docs/generalisation.md)

    p = cliargs.ArgumentParser(prog="facefind", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("capture", help="render a rig's pose grid into a capture dataset (MCAP)")
    c.add_argument("--rig", choices=["arm", "ptz"], required=True)
    c.add_argument("--persons", type=cliargs.persons, default="0", help="person ids, e.g. 0-9,12 (default 0)")
    c.add_argument("--variants", type=cliargs.variants, default="0",
                   help="capture variants, e.g. 0,1 (ptz train/test images)")
    c.add_argument("--out", type=Path, default=None, help="output .mcap (default data/captures/<rig>-<hash>.mcap)")
    c.add_argument("--fine-tilt", action="store_true", help="ptz: the paper's 13pi/8748 tilt step")
    c.add_argument("--width", type=cliargs.positive_int, default=None)
    c.add_argument("--height", type=cliargs.positive_int, default=None)
    c.add_argument("--jpeg", action="store_true", help="also store full-resolution JPEG frames")
    c.add_argument("--workers", type=cliargs.positive_int, default=None, help="processes (default: every core)")
    c.add_argument("--force", action="store_true", help="overwrite an existing file made with other parameters")
    c.add_argument("--randomise", type=rl_args.randomise, default=None, metavar="KEY=VALUE,...",
                   help="one draw per scene: lifelike persons, rooms, light, camera (facefind_common/sim/randomise.py;"
                        " 'people' = all of them)")
    c.add_argument("--seed", type=int, default=0, help="--randomise: the seed of every scene's draw")
    from facefind_common.envs.photo import add_photo_arguments  # --photo, --panorama, --hfov, --person-box, ...

    add_photo_arguments(c)
    c.set_defaults(func=_capture)

    o = sub.add_parser("oracle", help="BFS optimal steps from every start of a capture")
    o.add_argument("dataset", type=rl_args.capture_file)
    o.set_defaults(func=_oracle)
    u = sub.add_parser("up", help="start the whole system on loopback (the embedded default)")
    u.add_argument("--rig", choices=["arm", "ptz"], default="ptz")
    u.add_argument("--actors", type=cliargs.positive_int, default=2)
    u.add_argument("--env", choices=["mixed", "replay", "sim"], default=None,
                   help="actor envs (default: ptz mixed live-sim + replay, arm replay)")
    u.add_argument("--persons", type=cliargs.persons, default="0")
    u.add_argument("--eval-persons", type=cliargs.persons, default=None)
    u.add_argument("--eval-variant", type=cliargs.variants, default=None,
                   help="ptz: capture variant(s) the evaluator tests on, e.g. 1 (the paper's test images)")
    u.add_argument("--port", type=cliargs.port, default=7447)
    u.add_argument("--run-dir", type=cliargs.out_dir, default=None)
    u.add_argument("--until-success", type=cliargs.fraction, default=None)
    u.add_argument("--time-budget", type=cliargs.positive_seconds, default=None, metavar="SECONDS")
    u.add_argument("--no-record", action="store_true", help="do not start the MCAP recorder")
    u.add_argument("--init", type=rl_args.weights, default=None, metavar="WEIGHTS",
                   help="the learner starts from these weights (fine-tuning, e.g. pretrained:ptz with --dataset)")
    u.add_argument("--record-max-mb", type=cliargs.number_in(16.0, 1e9, what="a size in MB"), default=2048.0,
                   metavar="MB", help="the recording's retention: oldest files deleted past this (default 2048; "
                                      "docs/recording.md)")
    u.add_argument("--no-bridge", action="store_true", help="ptz: do not start the camera emulator and bridge")
    u.add_argument("--no-live-view", action="store_true", help="do not start the Foxglove live view")
    u.add_argument("--live-view-port", type=cliargs.port, default=8765,
                   help="the live view's WebSocket port (default 8765; ws://localhost:PORT)")
    u.add_argument("--no-auth", action="store_true",
                   help="debugging: a router without authentication or access control (default: credentials in "
                        "RUN/secrets, written on first use; docs/security.md)")
    u.add_argument("--set", action="append", type=rl_args.dqn_override, metavar="KEY=VALUE",
                   help="learner DQNConfig override")
    u.add_argument("--dataset", type=rl_args.capture_file, default=None,
                   help="capture for replay actors and the evaluator")
    u.add_argument("--eval-every", type=cliargs.positive_int, default=5000, help="evaluator: every this many updates")
    u.add_argument("--epsilon", default="linear", type=cliargs.epsilon_arg,
                   help="actors' exploration: linear (facefind train's schedule, sent by the learner; the default), "
                        "apex (the Ape-X extension: per-actor eps_i = 0.4^(1+7i/(N-1))) or a fixed number")
    u.add_argument("--seed", type=int, default=None,
                   help="seeds the learner (DQNConfig.seed) and the actors (each offsets it by its index); default 0")
    u.add_argument("--augment", type=_checked_text(augment_arg), default=None, metavar="KEY=VALUE,...",
                   help="replay actors: augment states "
                        "(brightness, contrast, noise_std, blur_sigma, shift_pad, mirror)")
    u.add_argument("--randomise", type=_checked_text(rl_args.randomise), default=None, metavar="KEY=VALUE,...",
                   help="live-sim actors: per-episode domain randomisation (facefind_common/sim/randomise.py)")
    u.set_defaults(func=_up)

    for name in SERVICES:
        sp = sub.add_parser(name, help=f"run the {name} service (arguments pass through; see {name} --help)",
                            add_help=False)
        sp.add_argument("service_args", nargs=argparse.REMAINDER)
        sp.set_defaults(func=lambda a, name=name: _service(name, a.service_args))

    al = sub.add_parser("alive", help="is a component's liveliness token present? (exit 0/1; healthchecks)")
    al.add_argument("component", help="component id, or 'auto' for actor-<hostname>")
    al.add_argument("--rig", choices=["arm", "ptz"], default="ptz")
    al.add_argument("--connect", type=cliargs.endpoint, default="tcp/127.0.0.1:7447")
    al.add_argument("--timeout", type=cliargs.positive_seconds, default=3.0)
    al.set_defaults(func=_alive)

    se = sub.add_parser("secrets", help="bus credentials: one identity per role, the router's access control")
    se_sub = se.add_subparsers(dest="secrets_command", required=True)
    si = se_sub.add_parser("init", help="write DIR/<role>.json, users.txt, router.json5 (and --tls certificates)")
    si.add_argument("dir", type=cliargs.out_dir)
    si.add_argument("--tls", action="store_true", help="also a private CA and certificates for mutual TLS")
    si.add_argument("--force", action="store_true", help="regenerate every credential and certificate")
    from facefind_common.transport.auth import host_name

    si.add_argument("--host", action="append", default=[], metavar="NAME", type=cliargs.arg_type(host_name),
                    help="--tls: a name or IP clients reach the router by (repeatable; localhost, 127.0.0.1 "
                         "and router are always in)")
    si.set_defaults(func=_secrets_init)

    from facefind_common.ops.find import add_find_parser
    from facefind_common.ops.replaytool import add_inspect_parser, add_replay_parser
    from facefind_common.ops.status import add_status_parser
    from facefind_common.report.figures import add_report_parser

    add_status_parser(sub)
    add_report_parser(sub)
    add_replay_parser(sub)
    add_inspect_parser(sub)
    add_find_parser(sub)

    t = sub.add_parser("train", help="single-process DQN training (the reference loop)")
    t.add_argument("--rig", choices=["arm", "ptz"], default="arm")
    t.add_argument("--env", choices=["replay", "sim"], default="replay", help="replay a capture or render live")
    t.add_argument("--dataset", type=rl_args.capture_file, default=None, action="append",
                   help="capture .mcap (default: captured on first use); repeat to train on several at once")
    t.add_argument("--persons", type=cliargs.persons, default=None,
                   help="training persons, e.g. 0-9 (default: every person of --dataset, else 0)")
    t.add_argument("--eval-persons", type=cliargs.persons, default=None,
                   help="held-out persons to evaluate on, e.g. 10-14")

    t.add_argument("--variants", type=cliargs.variants, default=None,
                   help="capture variants to train on, e.g. 0,1 (default: 0, or all the --dataset has)")
    t.add_argument("--eval-variant", type=cliargs.variants, default=None,
                   help="capture variant(s) to evaluate on (ptz: the paper's other image set, e.g. 1)")
    t.add_argument("--eval-dataset", type=rl_args.capture_file, default=None, action="append",
                   help="capture to evaluate on (default: --dataset, else captured on first use); repeat for "
                        "several; --eval-persons defaults to every person they hold")
    t.add_argument("--augment", type=augment_arg, default=None, metavar="KEY=VALUE,...",
                   help="augment training states: brightness, contrast, noise_std, blur_sigma, shift_pad, mirror (ptz)")
    t.add_argument("--randomise", type=rl_args.randomise, default=None, metavar="KEY=VALUE,...",
                   help="--env sim: per-episode domain randomisation (facefind_common/sim/randomise.py)")
    t.add_argument("--init", type=rl_args.weights, default=None, metavar="WEIGHTS",
                   help="fine-tune from a checkpoint (file or run folder) or pretrained:ptz")
    t.add_argument("--total-env-steps", type=cliargs.positive_int, default=None)
    t.add_argument("--until-success", type=cliargs.fraction, default=None,
                   help="stop once an eval reaches this success")
    t.add_argument("--set", action="append", type=rl_args.dqn_override, metavar="KEY=VALUE",
                   help="override a DQNConfig field")
    t.add_argument("--run-dir", type=cliargs.out_dir, default=None)
    t.add_argument("--device", default="cpu", help="torch device: cpu (default), cuda, cuda:N, mps")
    t.add_argument("--resume", type=rl_args.train_run, default=None, metavar="RUN_DIR",
                   help="continue a run from its checkpoint")
    t.set_defaults(func=lambda a: __import__("facefind_common.rl.train", fromlist=["run"]).run(a))
    return p


def _service(name: str, argv: list[str]) -> int:
    import importlib

    return int(importlib.import_module(SERVICES[name]).main(argv) or 0)


def main(argv: list[str] | None = None) -> int:
    """Bad arguments: one line and exit 2 (cliargs); anything unexpected: its traceback, marked as a bug."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in SERVICES:  # argparse's REMAINDER cannot take a leading option: hand over directly
        return cliargs.guarded_main(f"facefind {argv[0]}", lambda rest: _service(argv[0], rest), argv[1:])
    args = build_parser().parse_args(argv)
    return cliargs.guarded_main(f"facefind {args.command}", lambda _: _command(args))


def _command(args) -> int:
    from facefind_common.envs.dataset import DatasetError

    try:
        return int(args.func(args) or 0)
    except (DatasetError, FileNotFoundError) as e:
        print(f"facefind {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        checkpoint = sys.modules.get("facefind_common.rl.checkpoint")  # not imported: e cannot be its error
        if checkpoint is None or not isinstance(e, checkpoint.CheckpointError):
            raise
        print(f"facefind {args.command}: error: {e}", file=sys.stderr)  # e.g. --init or --resume weights
        return 2


if __name__ == "__main__":
    sys.exit(main())
