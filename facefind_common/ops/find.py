"""`facefind find`: point a camera at the face, with the shipped weights or your own, in one command.

    facefind find --emulator --save episode.gif                      # the emulated EVI-D70, pretrained:ptz
    facefind find --camera visca-udp://192.0.2.10 --video rtsp://192.0.2.10/stream1
    facefind find --camera /dev/ttyUSB0 --video /dev/video0 --weights runs/20260101-120000
    facefind find --connect tcp/127.0.0.1:7447                       # ask a running bridge (--mode find)

One greedy episode of the paper's MDP (at most --max-steps, the paper's 20) from where the camera points
now, with the camera code the PTZ bridge uses (camera/world.py: every move verified by the position
inquiry, frames only from after the move, the paper's soft limits: an action that would leave them ends
the episode and sends nothing). Standalone: no router, no learner. `--connect` instead sends the request
to a bridge in find mode over the bus, as the operator (credentials as `facefind status` finds them).

Prints the start and every step (action, the detected face box, its centring ratio against tau, reward)
and the outcome. Exit status: 0 the face is centred, 1 it is not (step limit, edge of the range, a camera
that stopped answering mid-episode, Ctrl-C), 2 bad input (a URL, weights, a camera or video that does not
answer at the start, a bridge that is not there). Ctrl-C: the episode stops after the move under way and the
camera gets a pan-tilt Stop; a second Ctrl-C stops at once.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facefind_common.camera.world import CameraStuck, CameraWorld, Episode, Observation, StepResult, WorldConfig
from facefind_common.core.mdp import MAX_STEPS, TAU, short_action_label, to_state
from facefind_common.transport import keys
from facefind_common.utils import cliargs

PROG = "facefind find"
RIG = "ptz"
FIND_KEY = keys.find_key(RIG)  # the bridge's find queryable (the key space: transport/keys.py)
SAVE_SUFFIXES = (".png", ".gif", ".mp4")
EMULATOR_START_DEG = (24.0, -12.0)  # where --emulator points the camera first: the face is 5 steps away


class FindError(Exception):
    """Bad input: one line for the user, exit status 2."""


@dataclass(frozen=True)
class SimCameraConfig:
    """The emulated camera `--emulator` starts as a child (python -m services.camera_emulator)."""

    person: int = 0
    variant: int = 0
    time_scale: float = 0.25  # moves 4x faster than the EVI-D70's, as `facefind up` runs it
    ready_timeout_s: float = 90.0  # the pybullet scene loads in a few seconds on an idle machine


# ---------------------------------------------------------------------------------------------------- pieces

def load_policy(weights: str):
    """A greedy Policy (runtime/actor.py) pinned to `weights`: pretrained:ptz, a run folder or a checkpoint."""
    from facefind_common.rl.checkpoint import CheckpointError
    from facefind_common.runtime.actor import Policy

    policy = Policy()
    try:
        policy.load_file(weights)
    except (CheckpointError, FileNotFoundError, OSError) as e:
        raise FindError(f"argument --weights: {e}") from None
    return policy


def start_emulator(cfg: SimCameraConfig, workdir: Path):
    """The camera emulator as a child on free loopback ports (VISCA over IP + MJPEG); (child, urls)."""
    from facefind_common.utils.procs import Child, service_argv

    log = workdir / "camera-emulator.log"
    child = Child("camera-emulator", service_argv(
        "services.camera_emulator", "--persons", str(cfg.person), "--variant", str(cfg.variant),
        "--serial-port", "-1", "--tcp-port", "-1", "--udp-port", "0", "--http-port", "0",
        "--time-scale", str(cfg.time_scale)), log, own_session=True)  # Ctrl-C: the camera stops first
    deadline = time.monotonic() + cfg.ready_timeout_s
    while time.monotonic() < deadline:
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith("{"):
                try:
                    urls = json.loads(line)
                except ValueError:
                    continue
                if "udp" in urls and "mjpeg" in urls:
                    return child, urls
        if not child.alive:
            raise FindError(f"the camera emulator exited: {child.tail(3).strip() or 'no output'}")
        time.sleep(0.1)
    child.stop()
    raise FindError(f"the camera emulator printed no URLs within {cfg.ready_timeout_s:.0f} s")


def start_photo_camera(path: Path, *, panorama: bool = False, hfov_deg: float | None = None,
                       time_scale: float = SimCameraConfig.time_scale):
    """The emulated EVI-D70 in this process, its video the views of a photo or 360 degree panorama
    (envs/photo.py PhotoCamera: the sim PtzRig's intrinsics, pinhole reprojection) on the PTZ rig's whole grid;
    around a plain photo the camera sees a blank wall in its mean colour. (emulator, urls, grid)"""
    from facefind_common.camera.emulator import CameraEmulator
    from facefind_common.camera.emulator import EmulatorConfig as CameraConfig
    from facefind_common.envs.photo import PhotoCamera, PhotoError, PhotoSource, load_image

    try:
        h, w = load_image(path).shape[:2]
        # The whole image as the person box: find needs no body parts, and HOG misses portraits.
        cam = PhotoCamera(PhotoSource(str(path), projection="equirectangular" if panorama else "pinhole",
                                      hfov_deg=hfov_deg, person_boxes=((0, 0, w, h),), outside="fill"))
    except (PhotoError, OSError) as e:
        raise FindError(f"argument --photo: {e}") from None
    view = cam.view
    rng = np.random.default_rng(0)

    def frame(pan_rad: float, tilt_rad: float) -> np.ndarray:  # VISCA pans right for +, the photo's pose left
        rgb = cam.frame({"pan": -pan_rad, "tilt": tilt_rad})
        # +-1 grey level of sensor noise, as the sim camera's: two poses that both see only the blank wall
        # around the photo would otherwise look like a frozen video to the world (frames.fresh_frame)
        return np.clip(rgb + rng.integers(-1, 2, rgb.shape, dtype=np.int16), 0, 255).astype(np.uint8)

    emulator = CameraEmulator(CameraConfig(serial_port=None, tcp_port=None, udp_port=0, http_port=0,
                                           time_scale=time_scale, width=view.width, height=view.height,
                                           motion_fps=10.0), frame_fn=frame).start()
    return emulator, emulator.urls, cam.grid


def open_world(camera_url: str, video: str, *, model: str = "EVI-D70", address: int = 1, baud: int = 9600,
               world: WorldConfig | None = None, grid=None) -> CameraWorld:
    """The camera and its video as the MDP; FindError when the URL is malformed or the camera does not answer."""
    from facefind_common.camera.driver import DriverConfig, PTZCamera, open_transport
    from facefind_common.camera.frames import Grabber
    from facefind_common.camera.visca import MODELS, ViscaError

    try:
        open_transport(camera_url)
    except ValueError as e:
        raise FindError(f"argument --camera: {e}") from None
    try:
        camera = PTZCamera(camera_url, MODELS[model], address, DriverConfig(baud=baud))
    except (ViscaError, OSError) as e:
        raise FindError(f"the camera at {camera_url} does not answer: {e}") from None
    try:
        return CameraWorld(camera, Grabber(video), world or WorldConfig(), grid)
    except BaseException:
        camera.close()
        raise


def point_at(world: CameraWorld, pan_deg: float, tilt_deg: float) -> None:
    """Move the camera to (pan, tilt) degrees in its own convention (VISCA: pan + right, tilt + up), within
    the soft limits (OutOfRange otherwise: nothing is sent)."""
    from facefind_common.camera.driver import OutOfRange
    from facefind_common.camera.visca import ViscaError

    m = world.camera.model
    try:
        world.camera.absolute_units(m.rad_to_units(math.radians(pan_deg)), m.rad_to_units(math.radians(tilt_deg)))
    except OutOfRange as e:
        raise FindError(f"argument --start: {e}") from None
    except ViscaError as e:
        raise FindError(f"the camera did not move to the start pose: {e}") from None


@dataclass(eq=False)
class FindResult:
    episode: Episode
    located_units: tuple[int, int]  # where the camera pointed when the find began
    moved_to_grid: bool

    @property
    def found(self) -> bool:
        return self.episode.outcome == "success"


def find_face(world: CameraWorld, policy, *, max_steps: int = MAX_STEPS, stop: threading.Event | None = None,
              on_start=None, on_step=None) -> FindResult:
    """One greedy episode from where the camera points (CameraWorld.start_here), as the bridge's find runs it.
    A camera or video that fails before the first step is FindError (bad input); after it, the episode ends
    as aborted (kept in the result)."""
    import dataclasses

    from facefind_common.camera.world import run_episode

    stop = stop or threading.Event()
    world.config = dataclasses.replace(world.config, max_steps=max_steps)
    try:
        start, located, moved = world.start_here()
    except CameraStuck as e:
        what = "the video gives no fresh frames" if e.reason in ("no_video", "frozen_video") else \
            "the camera does not answer"
        raise FindError(f"{what} ({e})") from None
    if on_start is not None:
        on_start(start, located, moved)
    if start.success:
        return FindResult(Episode(start, outcome="success", reason="already_centred"), located, moved)

    def choose(obs: Observation) -> tuple[int, int]:
        return int(policy.act(obs.state[None])[0]), policy.version

    ep = run_episode(world, choose, start, lambda: not stop.is_set(), on_step)
    return FindResult(ep, located, moved)


# ------------------------------------------------------------------------------------------------ the episode

def _deg(world: CameraWorld, units: tuple[int, int]) -> str:
    m = world.camera.model
    return f"pan {math.degrees(m.units_to_rad(units[0])):+6.1f} tilt {math.degrees(m.units_to_rad(units[1])):+6.1f} deg"


def describe(obs: Observation, tau: float = TAU) -> str:
    """The detection: the face box in frame pixels and its centring ratio D / (H + W) against tau."""
    if obs.box is None or obs.ratio is None:
        return "no face"
    x, y, w, h = obs.box
    mark = "<=" if obs.ratio <= tau else "> "
    return f"face {w}x{h} at ({x},{y})  ratio {obs.ratio:.3f} {mark} tau {tau:g}"


def episode_frames(result: FindResult):
    """The episode as recording.episodes.EpisodeFrames (84x84 states, face boxes), for its drawing."""
    from facefind_common.recording.episodes import EpisodeFrames

    ep = result.episode
    obs = [ep.start] + [s.obs for s in ep.steps]
    last = ep.steps[-1] if ep.steps else None
    return EpisodeFrames(rig=RIG, actor="find", episode=0, frames=np.stack([o.state for o in obs]),
                         actions=np.asarray(ep.actions, np.int64),
                         rewards=np.asarray([s.reward for s in ep.steps], np.float32),
                         terminated=bool(last.terminated) if last else ep.outcome == "success",
                         truncated=bool(last.truncated) if last else False,
                         faces=np.asarray([o.face() for o in obs], np.float32), complete=not ep.aborted)


def save_episode(frames, path: Path, scale: int = 4, frame_ms: int = 600) -> int:
    """Writes the frames with the face box and tau circle (recording/episodes.py annotated_frames) as a .png strip, an
    animated .gif or an .mp4; returns the number of frames."""
    from facefind_common.recording.episodes import annotated_frames, episode_strip

    images = annotated_frames(frames, scale)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".png":
        episode_strip(images).save(path)
    elif suffix == ".gif":
        images[0].save(path, save_all=True, append_images=images[1:], duration=frame_ms, loop=0)
    else:
        import cv2

        w, h = images[0].size
        out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 1000.0 / frame_ms, (w, h))
        if not out.isOpened():
            raise FindError(f"argument --save: OpenCV cannot write {path} (no mp4v encoder)")
        try:
            for img in images + images[-1:]:  # the last frame held one more period: the end is visible
                out.write(cv2.cvtColor(np.asarray(img), cv2.COLOR_RGB2BGR))
        finally:
            out.release()
    return len(images)


def _outcome_line(result: FindResult, world: CameraWorld) -> str:
    ep = result.episode
    final = ep.final
    where = _deg(world, final.units)
    n = len(ep.steps)
    if result.found:
        how = "already centred, no move" if ep.reason == "already_centred" else f"after {n} step{'s' * (n != 1)}"
        return f"found: the face is centred ({how}); camera at {where}, ratio {final.ratio:.3f}"
    why = {"max_steps": f"no centred face within {n} steps (--max-steps)",
           "out_of_range": "the next move would leave the soft limits (nothing sent)",
           "stopped": "stopped (Ctrl-C)"}.get(ep.reason, f"the camera stopped answering ({ep.reason})")
    return f"not found: {why}; camera at {where}"


# ---------------------------------------------------------------------------------------------- over the bus

def find_over_bus(endpoint: str, max_steps: int, timeout_s: float) -> dict:
    """Ask a running bridge (find mode) for one find, as the operator; its reply (bridge.find) as a dict."""
    import msgpack

    from facefind_common.ops.operator import ConnectProblem, open_operator_session

    try:
        session = open_operator_session(endpoint)
    except ConnectProblem as e:
        raise FindError(str(e)) from None
    with session:
        replies = list(session.get(f"{FIND_KEY}?max_steps={max_steps}", timeout=timeout_s))
    for reply in replies:
        if reply.ok is not None:
            try:
                answer = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
            except (ValueError, msgpack.UnpackException) as e:
                raise FindError(f"the bridge's reply is not a find result: {e}") from None
            if isinstance(answer, dict):
                return answer
            raise FindError("the bridge's reply is not a find result")
        raise FindError(f"the bridge refused the find: {reply.err.payload.to_bytes().decode(errors='replace')}")
    raise FindError(f"no bridge in find mode answered at {endpoint} within {timeout_s:g} s (start one: facefind "
                    "bridge --mode find --weights pretrained:ptz --camera URL --video SOURCE --connect ENDPOINT)")


def _bus_frames(answer: dict):
    """The final frame of a bridge's reply (its JPEG and face box) as one EpisodeFrames frame."""
    import cv2

    from facefind_common.recording.episodes import EpisodeFrames

    rgb = cv2.imdecode(np.frombuffer(answer.get("jpeg") or b"", np.uint8), cv2.IMREAD_COLOR)
    if rgb is None:
        raise FindError("argument --save: the bridge's reply has no frame")
    h, w = rgb.shape[:2]
    box = answer.get("face_box")
    face = [np.nan] * 4 if not box else [box[0] / w, box[1] / h, box[2] / w, box[3] / h]
    return EpisodeFrames(rig=RIG, actor="bridge", episode=0, frames=to_state(rgb[..., ::-1])[None],
                         actions=np.zeros(0, np.int64), rewards=np.zeros(0, np.float32),
                         terminated=bool(answer.get("success")), truncated=False,
                         faces=np.asarray([face], np.float32), complete=True)


def _run_over_bus(args) -> int:
    answer = find_over_bus(args.connect, args.max_steps, args.timeout)
    print(f"{PROG}: bridge at {args.connect}, weights version {answer.get('weights_version')}", flush=True)
    for i, a in enumerate(answer.get("actions") or [], 1):
        print(f"step {i:2d}  {short_action_label(RIG, int(a)):<16}", flush=True)
    ratio = answer.get("ratio")
    units = answer.get("final_pose_units") or ["?", "?"]
    tail = f"camera at VISCA units pan {units[0]} tilt {units[1]}" + (
        "" if ratio is None else f", ratio {ratio:.3f}")
    steps = answer.get("steps", 0)
    if args.save:
        n = save_episode(_bus_frames(answer), args.save)
        print(f"saved {args.save} ({n} frame: the bridge sends the final one)", flush=True)
    if answer.get("success"):
        print(f"found: the face is centred after {steps} steps; {tail}", flush=True)
        return 0
    print(f"not found: {answer.get('outcome')} ({answer.get('reason')}) after {steps} steps; {tail}", flush=True)
    return 1


# ---------------------------------------------------------------------------------------------- standalone

def _run_standalone(args, stop: threading.Event) -> int:
    import torch

    torch.set_num_threads(1)  # one 84x84 state a step
    policy = load_policy(args.weights)  # before anything moves
    world_cfg = WorldConfig(pan_sign=args.pan_sign, tilt_sign=args.tilt_sign, max_steps=args.max_steps)
    with tempfile.TemporaryDirectory(prefix="facefind-find-") as tmp:
        emulator = grid = None
        camera_url, video, start = args.camera, args.video, args.start
        if args.emulator:
            emulator, urls = start_emulator(SimCameraConfig(person=args.person, variant=args.variant), Path(tmp))
            start = start or EMULATOR_START_DEG
            what = f"emulated EVI-D70 (person {args.person}, variant {args.variant})"
        elif args.photo:
            emulator, urls, grid = start_photo_camera(args.photo, panorama=args.panorama, hfov_deg=args.hfov)
            what = f"emulated EVI-D70 over {args.photo} ({grid.shape[0]} x {grid.shape[1]} poses)"
        if emulator is not None:
            camera_url, video = urls["udp"], urls["mjpeg"]
            print(f"{PROG}: {what} at {camera_url}, video {video}", flush=True)
        try:
            world = open_world(camera_url, video, model=args.model, address=args.address, baud=args.baud,
                               world=world_cfg, grid=grid)
            try:
                return _episode(args, world, policy, start, stop)
            finally:
                world.close()
        finally:
            if emulator is not None:
                emulator.stop()


def _episode(args, world: CameraWorld, policy, start, stop: threading.Event) -> int:
    from facefind_common.camera.visca import ViscaError

    source = "pretrained" if str(args.weights).startswith("pretrained:") else "checkpoint"
    print(f"{PROG}: weights {args.weights} ({source}, {policy.version} updates), at most {args.max_steps} steps, "
          f"tau {world.config.tau:g}; angles as the camera counts them (pan + right, tilt + up)", flush=True)
    interrupted = False
    try:
        if start is not None:
            point_at(world, *start)

        def on_start(obs: Observation, located: tuple[int, int], moved: bool) -> None:
            grid = " (moved to the nearest grid pose)" if moved else ""
            print(f"start    {_deg(world, obs.units)}{grid}   {describe(obs, world.config.tau)}", flush=True)

        def on_step(action: int, step: StepResult) -> None:
            what = "out of range: nothing sent" if step.out_of_range else describe(step.obs, world.config.tau)
            print(f"step {world.t:2d}  {short_action_label(RIG, action):<16} {_deg(world, step.obs.units)}   "
                  f"{what}   reward {step.reward:+.2f}", flush=True)

        result = find_face(world, policy, max_steps=args.max_steps, stop=stop, on_start=on_start, on_step=on_step)
        interrupted = stop.is_set()
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if interrupted:  # Ctrl-C: whatever the camera was doing, it stops
            with contextlib.suppress(ViscaError, OSError):
                world.camera.stop()
    print(_outcome_line(result, world), flush=True)
    if args.save:
        n = save_episode(episode_frames(result), args.save)
        print(f"saved {args.save} ({n} frames)", flush=True)
    return 0 if result.found else 1


# ------------------------------------------------------------------------------------------------ the command

def _save_path(text: str) -> Path:
    path = Path(text)
    if path.suffix.lower() not in SAVE_SUFFIXES:
        raise argparse.ArgumentTypeError(f"{text!r}: the episode is saved as {', '.join(SAVE_SUFFIXES)}")
    return path


def _degrees_pair(text: str) -> tuple[float, float]:
    try:
        pan, tilt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not PAN,TILT in degrees, e.g. -15,5") from None
    if not (math.isfinite(pan) and math.isfinite(tilt)):
        raise argparse.ArgumentTypeError(f"{text!r}: PAN,TILT must be finite")
    return pan, tilt


def add_find_parser(sub) -> argparse.ArgumentParser:
    from facefind_common.camera.visca import MODELS

    f = sub.add_parser("find", help="point a camera at the face: one greedy episode (exit 0 found, 1 not, 2 bad input)",
                       description="Point a camera at the face: one greedy episode of the paper's MDP with the "
                                   "shipped weights or yours. Exit status 0 found, 1 not found, 2 bad input.")
    where = f.add_mutually_exclusive_group(required=True)
    where.add_argument("--camera", metavar="URL",
                       help="VISCA link: /dev/ttyUSB0, COM3, socket://h:p, rfc2217://h:p, visca-udp://h[:52381], "
                            "visca-tcp://h:p (with --video)")
    where.add_argument("--emulator", action="store_true",
                       help="the emulated EVI-D70 over the pybullet scene, started for this find")
    where.add_argument("--photo", type=Path, metavar="FILE", help="a virtual camera over a photo or panorama")
    where.add_argument("--connect", type=cliargs.endpoint, metavar="ENDPOINT",
                       help="ask a running bridge in find mode over the bus, e.g. tcp/127.0.0.1:7447")
    f.add_argument("--video", metavar="SOURCE", help="--camera: device index, /dev/videoN, rtsp:// or http:// MJPEG")
    f.add_argument("--weights", default=None, metavar="WEIGHTS",
                   help="pretrained:ptz (default), a run folder or a checkpoint file (not with --connect: the "
                        "bridge acts with its own)")
    f.add_argument("--max-steps", type=cliargs.int_at_least(1, 1000), default=MAX_STEPS,
                   help=f"step limit (default {MAX_STEPS}, the paper's)")
    f.add_argument("--save", type=_save_path, default=None, metavar="FILE",
                   help="the episode's frames with the face box and tau circle: .png (strip), .gif or .mp4")
    f.add_argument("--start", type=_degrees_pair, default=None, metavar="PAN,TILT",
                   help="move the camera here first, degrees as the camera counts them (pan + right, tilt + up); "
                        f"--emulator default {EMULATOR_START_DEG[0]:g},{EMULATOR_START_DEG[1]:g}, else where it points")
    g = f.add_argument_group("camera")
    g.add_argument("--model", default="EVI-D70", choices=sorted(MODELS))
    g.add_argument("--address", type=int, default=1, choices=range(1, 8))
    g.add_argument("--baud", type=int, default=9600, help="RS-232 links")
    g.add_argument("--pan-sign", type=int, choices=(-1, 1), default=-1, help="as the bridge's (default -1)")
    g.add_argument("--tilt-sign", type=int, choices=(-1, 1), default=1, help="-1: ceiling mount with image flip")
    g = f.add_argument_group("--photo")
    p = g.add_mutually_exclusive_group()
    p.add_argument("--panorama", action="store_true", help="--photo is a 2:1 equirectangular 360 degree panorama")
    p.add_argument("--hfov", type=cliargs.number_in(1.0, 179.0, what="a field of view"), default=None, metavar="DEG",
                   help="--photo's horizontal field of view (default: from the largest face, 0.16 m wide at 3 m)")
    g = f.add_argument_group("--emulator")
    g.add_argument("--person", type=cliargs.int_at_least(0, cliargs.N_PERSONS - 1), default=0,
                   help="the sim person shown (default 0)")
    g.add_argument("--variant", type=int, choices=(0, 1), default=0, help="capture variant: light and clothes")
    f.add_argument("--timeout", type=cliargs.positive_seconds, default=120.0, metavar="SECONDS",
                   help="--connect: how long to wait for the bridge's answer (default 120)")
    f.set_defaults(func=run_find)
    return f


def run_find(args) -> int:
    """The command: 0 found, 1 not found, 2 bad input (one line on stderr)."""
    if args.camera and not args.video:
        return _bad("argument --video: --camera needs the camera's video (/dev/video0, rtsp://..., http://...)")
    if args.video and not args.camera:
        return _bad("argument --video: only with --camera (--emulator and --connect bring their own)")
    if args.connect and args.weights:
        return _bad("argument --weights: not with --connect (the bridge acts with its own --weights)")
    args.weights = args.weights or "pretrained:ptz"
    import logging

    import cv2

    # One line per step and one for the outcome: the camera code's retry warnings (video reopened, move
    # re-sent) would bury them, and a failure that matters ends in the outcome or error line anyway.
    quiet = logging.getLogger("facefind_common")
    level, cv_level = quiet.level, cv2.utils.logging.getLogLevel()
    quiet.setLevel(logging.ERROR)
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum, frame):
            if stop.is_set():  # the second Ctrl-C: now
                raise KeyboardInterrupt
            stop.set()
            print(f"{PROG}: stopping after this move (Ctrl-C again: at once)", file=sys.stderr, flush=True)

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        return _run_over_bus(args) if args.connect else _run_standalone(args, stop)
    except FindError as e:
        return _bad(str(e))
    except KeyboardInterrupt:
        print(f"{PROG}: stopped (Ctrl-C); the camera was sent a Stop", file=sys.stderr, flush=True)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        quiet.setLevel(level)
        cv2.utils.logging.setLogLevel(cv_level)


def _bad(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
    return 2
