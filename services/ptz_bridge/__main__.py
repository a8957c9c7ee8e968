"""python -m services.ptz_bridge: the PTZ bridge (collect / find / sweep) on a VISCA camera.

    python -m services.ptz_bridge --mode collect    # defaults: the emulator's default ports, router on 7447
    python -m services.ptz_bridge --camera /dev/ttyUSB0 --video /dev/video0 --mode find
    python -m services.ptz_bridge --camera visca-udp://192.168.0.100 --video rtsp://192.168.0.100/stream1 \\
        --mode sweep --fine-tilt --person 3 --out data/captures/ptz-real-3.mcap --jpeg
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import torch

from facefind_common.camera.driver import DriverConfig, PTZCamera, open_transport
from facefind_common.camera.frames import FreshConfig, Grabber
from facefind_common.camera.visca import MODELS, ViscaError
from facefind_common.core.grid import ptz_grid
from facefind_common.core.mdp import DetectorConfig
from facefind_common.runtime.actor import ActorConfig
from facefind_common.transport import bus
from facefind_common.utils.progress import add_progress_flag
from services.ptz_bridge.bridge import COMPONENT, RIG, Bridge, BridgeConfig, CameraWorld, WorldConfig, sub_grid, sweep

log = logging.getLogger("services.ptz_bridge")

DEFAULT_CAMERA = "visca-udp://127.0.0.1:52381"  # the emulator's (and Sony's) VISCA-over-IP port
DEFAULT_VIDEO = "http://127.0.0.1:8080/stream.mjpg"  # the emulator's MJPEG stream
PROG = "python -m services.ptz_bridge"


def _slice(text: str) -> slice:
    try:
        a, b = text.split(":")
        return slice(int(a) if a else None, int(b) if b else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not START:STOP (grid indices)") from None


def build_parser() -> argparse.ArgumentParser:
    from facefind_common.utils import cliargs

    p = cliargs.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--camera", default=DEFAULT_CAMERA,
                   help="VISCA link: /dev/ttyUSB0, socket://h:p, visca-udp://h[:52381], visca-tcp://h:p "
                        f"(default {DEFAULT_CAMERA})")
    p.add_argument("--video", default=DEFAULT_VIDEO,
                   help=f"video: device index, /dev/videoN, rtsp:// or http:// MJPEG (default {DEFAULT_VIDEO})")
    p.add_argument("--mode", choices=("collect", "find", "sweep"), default="collect")
    g = p.add_argument_group("Zenoh (collect, find)")
    g.add_argument("--connect", action="append", type=cliargs.endpoint, default=None,
                   help="endpoint (default tcp/127.0.0.1:7447)")
    g.add_argument("--zenoh-mode", choices=("client", "peer"), default="client")
    g.add_argument("--id", default=COMPONENT, help=f"component id (default {COMPONENT})")
    g = p.add_argument_group("acting (collect)")
    g.add_argument("--epsilon", default="linear", type=cliargs.epsilon_arg,
                   help="linear (default) | apex | a fixed value in [0, 1]")
    g.add_argument("--index", type=int, default=0, help="Ape-X epsilon: this actor's index")
    g.add_argument("--n-actors", type=int, default=1)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--weights", default=None, metavar="CHECKPOINT",
                   help="act with this checkpoint (file or run folder) instead of the learner's weights")
    g.add_argument("--max-episodes", type=int, default=None)
    g.add_argument("--max-epsilon", type=cliargs.number_in(0.0, 1.0, what="an epsilon"),
                   default=BridgeConfig.max_epsilon,
                   help="the most epsilon the camera acts with; a higher one from the bus (the learner's schedule "
                        f"starts at 1.0) is clamped, counted and logged (default {BridgeConfig.max_epsilon:g}: a "
                        "real camera explores slowly, the sim actors explore for it)")
    add_progress_flag(g)
    g = p.add_argument_group("camera")
    g.add_argument("--model", default="EVI-D70", choices=sorted(MODELS))
    g.add_argument("--address", type=int, default=1, choices=range(1, 8))
    g.add_argument("--baud", type=int, default=9600, help="RS-232 links")
    g.add_argument("--speed", type=lambda s: int(s, 0), default=None, help="VISCA speed byte (default: fastest)")
    g.add_argument("--ack-timeout", type=float, default=1.0, help="s, command -> ACK on serial/TCP")
    g.add_argument("--pan-sign", type=int, choices=(-1, 1), default=-1,
                   help="VISCA pan per MDP pan: -1 (default) = MDP +pan turns left, as in the sim")
    g.add_argument("--tilt-sign", type=int, choices=(-1, 1), default=1)
    g.add_argument("--tolerance-units", type=int, default=2, help="pose reached within this many units")
    g.add_argument("--fine-tilt", action="store_true", help="the paper's 13pi/8748 tilt grid")
    g = p.add_argument_group("video")
    g.add_argument("--settle-s", type=float, default=0.0, help="video latency: frames count this long after "
                                                               "the move completed")
    g.add_argument("--skip-frames", type=int, default=2, help="frames thrown away after that (default 2)")
    g.add_argument("--freeze-frames", type=int, default=10,
                   help="this many frames identical to the pre-move one = frozen video")
    g.add_argument("--frame-timeout", type=float, default=3.0, help="s without a fresh frame = no video")
    g = p.add_argument_group("sweep")
    g.add_argument("--out", type=Path, default=None, help="capture file (default data/captures/ptz-real-<time>.mcap)")
    g.add_argument("--person", type=int, default=-1, help="person label of the scene (default -1: unknown)")
    g.add_argument("--variant", type=int, default=0, help="capture variant label (0 train, 1 test)")
    g.add_argument("--pan-slice", type=_slice, default=None, help="START:STOP pan grid indices (default all)")
    g.add_argument("--tilt-slice", type=_slice, default=None, help="START:STOP tilt grid indices (default all)")
    g.add_argument("--jpeg", action="store_true", help="keep the full frames in the capture")
    g.add_argument("--no-progress", action="store_true")
    p.add_argument("--connect-timeout", type=float, default=None,
                   help="give up if the camera does not answer within this (default: keep trying; sweep 30 s)")
    p.add_argument("--log-level", default="INFO")
    return p


def open_camera(args, stop: threading.Event, timeout: float | None) -> PTZCamera | None:
    """PTZCamera(url), retried until it opens, `stop` is set or `timeout` passes (the emulator may start
    after the bridge, as in `facefind up`)."""
    driver = DriverConfig(baud=args.baud, ack_timeout_s=args.ack_timeout)
    deadline = None if timeout is None else time.monotonic() + timeout
    backoff = 0.2
    while not stop.is_set():
        try:
            return PTZCamera(args.camera, MODELS[args.model], args.address, driver)
        except (ViscaError, OSError) as e:
            if deadline is not None and time.monotonic() + backoff > deadline:
                log.error("camera %s: %s", args.camera, e)
                return None
            log.warning("camera %s: %s; retrying in %.1f s", args.camera, e, backoff)
            stop.wait(backoff)
            backoff = min(2 * backoff, 5.0)
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.index < max(args.n_actors, 1):  # before the camera moves, not at its first action
        parser.error(f"argument --index {args.index} must lie in 0..{max(args.n_actors, 1) - 1} (--n-actors)")
    if args.epsilon not in ("linear", "apex") and float(args.epsilon) > args.max_epsilon:
        parser.error(f"argument --epsilon {args.epsilon} is above --max-epsilon {args.max_epsilon:g}")
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        return _run(args, stop)
    finally:
        for sig, handler in previous.items():  # main() may run inside another program (tests)
            signal.signal(sig, handler)


def _run(args, stop: threading.Event) -> int:
    world_cfg = WorldConfig(
        fine_tilt=args.fine_tilt, pan_sign=args.pan_sign, tilt_sign=args.tilt_sign,
        tolerance_units=args.tolerance_units, speed=args.speed, detector=DetectorConfig(),
        fresh=FreshConfig(settle_s=args.settle_s, skip_frames=args.skip_frames, freeze_frames=args.freeze_frames,
                          timeout_s=args.frame_timeout))
    grid = ptz_grid(args.fine_tilt)
    if args.pan_slice or args.tilt_slice:
        try:
            grid = sub_grid(grid, args.pan_slice, args.tilt_slice)
        except ValueError as e:
            print(f"{PROG}: error: argument --pan-slice/--tilt-slice: {e}", file=sys.stderr)
            return 2
    if args.weights:
        from facefind_common.rl.checkpoint import CheckpointError, online_weights
        from facefind_common.rl.pretrained import resolve_weights

        try:  # before the camera moves: a bad file is the user's to fix (pretrained:ptz names the shipped one)
            online_weights(resolve_weights(args.weights))
        except (CheckpointError, FileNotFoundError) as e:
            print(f"{PROG}: error: argument --weights: {e}", file=sys.stderr)
            return 2
    try:
        open_transport(args.camera)  # a malformed URL will not get better by retrying
    except ValueError as e:
        print(f"{PROG}: error: argument --camera: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)  # one 84x84 frame per step: more threads only cost the other services CPU
    timeout = args.connect_timeout if args.connect_timeout is not None else (30.0 if args.mode == "sweep" else None)
    camera = open_camera(args, stop, timeout)
    if camera is None:
        return 1 if not stop.is_set() else 0
    world = CameraWorld(camera, Grabber(args.video), world_cfg, grid)
    try:
        if args.mode == "sweep":
            out = args.out or Path("data/captures") / f"ptz-real-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
            info = {"source": "visca", "model": camera.model.name, "url": args.camera, "video": args.video,
                    "address": args.address, "pan_sign": args.pan_sign, "tilt_sign": args.tilt_sign}
            path = sweep(world, out, camera_info=info, person=args.person, variant=args.variant, jpeg=args.jpeg,
                         progress=not args.no_progress)
            print(path, flush=True)
            return 0
        actor_cfg = ActorConfig(rig=RIG, actor_id=args.id, env="camera",
                                connect=tuple(args.connect or ActorConfig.connect), mode=args.zenoh_mode,
                                index=args.index, n_actors=args.n_actors, epsilon=args.epsilon, seed=args.seed,
                                max_episodes=args.max_episodes, weights=args.weights,
                                progress_every=args.progress_every)
        with bus.open_session(actor_cfg.mode, connect=actor_cfg.connect, role="bridge") as session:
            bridge = Bridge(actor_cfg, session, world, BridgeConfig(max_epsilon=args.max_epsilon))
            bridge.stop = stop
            try:
                bridge.run() if args.mode == "collect" else bridge.run_find()
            finally:
                bridge.close()  # closes the world too
            world = None
        return 0
    finally:
        if world is not None:
            world.close()


if __name__ == "__main__":
    from facefind_common.utils.cliargs import guarded_main

    sys.exit(guarded_main(PROG, main))
