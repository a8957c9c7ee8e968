"""The camera emulator with the pybullet PTZ scene as its video: `python -m services.camera_emulator`.

    python -m services.camera_emulator --persons 0 [--variant 0] [--noise 1] [any emulator flag]

Everything but the frame source is the emulator's (facefind_common/camera/emulator.py: VISCA over serial,
TCP and UDP, MJPEG, fault injection, --time-scale, the ports, the JSON line of URLs); the emulator's
--scene is ignored. The frame size defaults to the sim rig's (the same frames `make_sim_env("ptz")` sees).

Conventions. VISCA pans right for +pan, the sim rig (facefind_common/sim/rigs.py) turns left for +pan: a
camera at VISCA pan p looks where the sim's pose pan -p looks. The bridge maps its MDP pose (the sim's
convention, so that sim and real experience mean the same) to VISCA the same way (bridge --pan-sign -1).

Frames. The emulator calls SimFrames only when the pose changed (a camera that stands still sends its
held JPEG again: no render, no encode). Poses the VISCA units round a grid value into (e.g. -400 units =
-30 deg = -pi/6) are snapped back to the grid's exact float, so a frame at a grid pose is bit for bit the sim
env's frame. `noise` adds +-noise grey levels of sensor-like noise per call (default 1): every pose the
camera arrives at looks different from the one before, even where two neighbouring grid poses render
identically (a third of them do: flat ceiling and walls), which is what lets the bridge tell a frozen video
from a move. Measured over the 1196 grid poses of person 0 at 390x240: noise 1 + JPEG changes no success
decision (ratio <= tau) against the raw render.

Cost. Renders of grid poses are kept in an LRU of at most `cache_mb` (default 64 MB, 57 frames at the
default 780x480; `--cache-mb`); the poses a move passes through are not kept (they never come back
exactly). Without that bound the cache of 4096 frames of any pose grew to 4.6 GB (2.5 GB seen in
Compose); the rest of the process is about 170 MB (Python, numpy and OpenCV 80 MB; the pybullet client
with the person, the room's textures and its frame buffers about 90 MB). While the camera moves it
renders at most MOTION_FPS frames a second (`--motion-fps`), and at once when it arrives.
"""

from __future__ import annotations

import argparse
import sys
from collections import OrderedDict

import numpy as np

from facefind_common.camera import emulator
from facefind_common.camera.visca import EVI_D70
from facefind_common.core.grid import ptz_grid

OUTSIDE_GREY = 96  # the picture outside the sim rig's pose range (the bridge never goes there)
# A pybullet render at 780x480 takes about 35 ms: at 30 fps a moving camera would cost most of a core for
# frames taken on the way, which the bridge throws away (it waits for frames after the completion).
MOTION_FPS = 10.0


class SimFrames:
    """frame_fn(pan_rad, tilt_rad) -> RGB for CameraEmulator: the pybullet PTZ rig at the camera's pose."""

    def __init__(self, person: int = 0, variant: int = 0, width: int | None = None, height: int | None = None,
                 noise: int = 1, seed: int = 0, cache_mb: float = 64.0):
        from facefind_common.sim import make_rig

        if not 0 <= noise <= 8:
            raise ValueError(f"noise {noise} grey levels is not in 0..8")
        if not 0 <= cache_mb <= 65536:
            raise ValueError(f"cache of {cache_mb} MB is not in 0..65536")
        self.rig = make_rig("ptz", person, variant, width, height)
        self.width, self.height = self.rig.width, self.rig.height
        self.noise = noise
        self._rng = np.random.default_rng(seed)
        self._cache: OrderedDict[tuple[float, float], np.ndarray] = OrderedDict()  # grid poses only
        self._cache_bytes = 0
        self._cache_limit = int(cache_mb * 2**20)
        coarse, fine = ptz_grid(), ptz_grid(fine_tilt=True)
        self._pan_axis, self._tilt_axes = coarse.axes[0], (coarse.axes[1], fine.axes[1])
        self._half_unit = EVI_D70.units_to_rad(1) / 2
        self.renders = 0

    @staticmethod
    def _snap(value: float, axis, tolerance: float) -> float | None:
        i = round((value - axis.start) / axis.step)
        exact = float(axis.start + axis.step * i)  # the same float grid.pose() computes
        return exact if 0 <= i < axis.count and abs(exact - value) <= tolerance else None

    def _sim_pose(self, pan_rad: float, tilt_rad: float) -> tuple[float, float, bool]:
        """(pan, tilt, on the grid): VISCA (right +) -> the sim's pose (left +), snapped to the grid when the
        units round a grid value."""
        pan = -pan_rad
        snapped = self._snap(pan, self._pan_axis, 1e-7)
        pan, pan_on_grid = (pan, False) if snapped is None else (snapped, True)
        for axis, tol in zip(self._tilt_axes, (1e-7, self._half_unit), strict=True):
            snapped = self._snap(tilt_rad, axis, tol)
            if snapped is not None:
                return pan, snapped, pan_on_grid
        return pan, tilt_rad, False

    def sim_pose(self, pan_rad: float, tilt_rad: float) -> tuple[float, float]:
        return self._sim_pose(pan_rad, tilt_rad)[:2]

    def render(self, pan: float, tilt: float, keep: bool = True) -> np.ndarray:
        """The rig's frame at sim pose (pan, tilt); `keep`: hold it in the cache (grid poses)."""
        key = (pan, tilt)
        rgb = self._cache.get(key)
        if rgb is not None:
            self._cache.move_to_end(key)
            return rgb
        try:
            rgb = self.rig.render({"pan": pan, "tilt": tilt}).rgb
        except ValueError:  # outside the rig's range: nothing was modelled there
            rgb = np.full((self.height, self.width, 3), OUTSIDE_GREY, np.uint8)
        self.renders += 1
        if keep and rgb.nbytes <= self._cache_limit:
            self._cache[key] = rgb
            self._cache_bytes += rgb.nbytes
            while self._cache_bytes > self._cache_limit:
                self._cache_bytes -= self._cache.popitem(last=False)[1].nbytes
        return rgb

    @property
    def cache_bytes(self) -> int:
        return self._cache_bytes

    def __call__(self, pan_rad: float, tilt_rad: float) -> np.ndarray:
        pan, tilt, on_grid = self._sim_pose(pan_rad, tilt_rad)
        rgb = self.render(pan, tilt, keep=on_grid)
        if not self.noise:
            return rgb
        n = self._rng.integers(-self.noise, self.noise + 1, rgb.shape, dtype=np.int16)
        return np.clip(rgb + n, 0, 255).astype(np.uint8)

    def close(self) -> None:
        self.rig.close()


def _size(text: str) -> list[int]:
    try:
        size = [int(v) for v in text.lower().split("x")]
    except ValueError:
        size = []
    if len(size) != 2 or min(size) < 1:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT in pixels like 390x240, got {text!r}")
    return size


def build_parser() -> argparse.ArgumentParser:
    from facefind_common.utils import cliargs

    p = cliargs.ArgumentParser(
        prog="python -m services.camera_emulator", add_help=False,
        description="The EVI-D70 emulator with the pybullet PTZ scene as video. Every other flag is the "
                    "emulator's (python -m facefind_common.camera.emulator --help).")
    p.add_argument("--persons", type=cliargs.persons, default="0",
                   help="person ids as in facefind capture (the first is shown)")
    p.add_argument("--variant", type=int, default=0, choices=(0, 1), help="capture variant (train 0 / test 1)")
    p.add_argument("--noise", type=cliargs.int_at_least(0, 8), default=1,
                   help="sensor noise, +- grey levels per frame (0 = off, at most 8)")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--size", type=_size, default=None, help="WIDTHxHEIGHT (default: the sim rig's frame size)")
    p.add_argument("--cache-mb", type=cliargs.number_in(0.0, 65536.0, what="a size in MB"), default=64.0,
                   help="renders of grid poses kept, in MB (default 64; 0 = none)")
    p.add_argument("--motion-fps", type=cliargs.number_in(0.0, 1000.0, what="a frame rate"), default=MOTION_FPS,
                   help=f"renders a second while the camera moves (default {MOTION_FPS:g}; 0 = every frame); the "
                        "pose it arrives at is rendered at the next frame")
    p.add_argument("-h", "--help", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    from facefind_common.envs.capture import parse_persons

    args, rest = build_parser().parse_known_args(argv)
    if args.help:
        build_parser().print_help()
        print()
        return emulator.main(["--help"])
    person = parse_persons(args.persons)[0]  # checked by the parser (cliargs.persons)
    size = args.size or [None, None]
    try:
        frames = SimFrames(person, args.variant, *size, noise=args.noise, seed=args.noise_seed,
                           cache_mb=args.cache_mb)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        return emulator.main([*rest, "--size", f"{frames.width}x{frames.height}", "--motion-fps",
                              str(args.motion_fps)], frame_fn=frames)
    finally:
        frames.close()


if __name__ == "__main__":
    from facefind_common.utils.cliargs import guarded_main

    sys.exit(guarded_main("python -m services.camera_emulator", main))
