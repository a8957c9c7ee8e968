"""The camera emulator with the pybullet PTZ scene as its video: `python -m services.ptz_bridge.simcam`.

    python -m services.ptz_bridge.simcam --persons 0 [--variant 0] [--noise 1] [any emulator flag]

Everything but the frame source is the emulator's (services/ptz_bridge/emulator.py: VISCA over serial,
TCP and UDP, MJPEG, fault injection, --time-scale, the ports, the JSON line of URLs); the emulator's
--scene is ignored. The frame size defaults to the sim rig's (the same frames `make_sim_env("ptz")` sees).

Conventions. VISCA pans right for +pan, the sim rig (facefind_common/sim/rigs.py) turns left for +pan: a
camera at VISCA pan p looks where the sim's pose pan -p looks. The bridge maps its MDP pose (the sim's
convention, so that sim and real experience mean the same) to VISCA the same way (bridge --pan-sign -1).

Frames. Renders are cached by pose (a still camera costs a JPEG encode a frame, not a render). Poses the
VISCA units round a grid value into (e.g. -400 units = -30 deg = -pi/6) are snapped back to the grid's
exact float, so a frame at a grid pose is bit for bit the sim env's frame. `noise` adds +-noise grey levels
of sensor-like noise per frame (default 1): like a real sensor, two frames are then never identical, which
is what lets the bridge tell a frozen video from a still camera (a third of the rendered scene's
neighbouring grid poses look identical: flat ceiling and walls). Measured over the 1196 grid poses of
person 0 at 390x240: noise 1 + JPEG changes no success decision (ratio <= tau) against the raw render.
"""

from __future__ import annotations

import argparse
import sys
from collections import OrderedDict

import numpy as np

from facefind_common.grid import ptz_grid
from facefind_common.visca import EVI_D70

from . import emulator

OUTSIDE_GREY = 96  # the picture outside the sim rig's pose range (the bridge never goes there)


class SimFrames:
    """frame_fn(pan_rad, tilt_rad) -> RGB for CameraEmulator: the pybullet PTZ rig at the camera's pose."""

    def __init__(self, person: int = 0, variant: int = 0, width: int | None = None, height: int | None = None,
                 noise: int = 1, seed: int = 0, cache_size: int = 4096):
        from facefind_common.sim import make_rig

        if not 0 <= noise <= 8:
            raise ValueError(f"noise {noise} grey levels is not in 0..8")
        self.rig = make_rig("ptz", person, variant, width, height)
        self.width, self.height = self.rig.width, self.rig.height
        self.noise = noise
        self._rng = np.random.default_rng(seed)
        self._cache: OrderedDict[tuple[float, float], np.ndarray] = OrderedDict()
        self._cache_size = cache_size
        coarse, fine = ptz_grid(), ptz_grid(fine_tilt=True)
        self._pan_axis, self._tilt_axes = coarse.axes[0], (coarse.axes[1], fine.axes[1])
        self._half_unit = EVI_D70.units_to_rad(1) / 2
        self.renders = 0

    @staticmethod
    def _snap(value: float, axis, tolerance: float) -> float | None:
        i = round((value - axis.start) / axis.step)
        exact = float(axis.start + axis.step * i)  # the same float grid.pose() computes
        return exact if 0 <= i < axis.count and abs(exact - value) <= tolerance else None

    def sim_pose(self, pan_rad: float, tilt_rad: float) -> tuple[float, float]:
        """VISCA (right +) -> the sim's pose (left +), snapped to the grid when the units round a grid value."""
        pan = -pan_rad
        snapped = self._snap(pan, self._pan_axis, 1e-7)
        pan = pan if snapped is None else snapped
        for axis, tol in zip(self._tilt_axes, (1e-7, self._half_unit), strict=True):
            snapped = self._snap(tilt_rad, axis, tol)
            if snapped is not None:
                return pan, snapped
        return pan, tilt_rad

    def render(self, pan: float, tilt: float) -> np.ndarray:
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
        self._cache[key] = rgb
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return rgb

    def __call__(self, pan_rad: float, tilt_rad: float) -> np.ndarray:
        rgb = self.render(*self.sim_pose(pan_rad, tilt_rad))
        if not self.noise:
            return rgb
        n = self._rng.integers(-self.noise, self.noise + 1, rgb.shape, dtype=np.int16)
        return np.clip(rgb + n, 0, 255).astype(np.uint8)

    def close(self) -> None:
        self.rig.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.ptz_bridge.simcam", add_help=False,
        description="The EVI-D70 emulator with the pybullet PTZ scene as video. Every other flag is the "
                    "emulator's (python -m services.ptz_bridge.emulator --help).")
    p.add_argument("--persons", default="0", help="person ids as in facefind capture (the first is shown)")
    p.add_argument("--variant", type=int, default=0, choices=(0, 1), help="capture variant (train 0 / test 1)")
    p.add_argument("--noise", type=int, default=1, help="sensor noise, +- grey levels per frame (0 = off)")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--size", default=None, help="WIDTHxHEIGHT (default: the sim rig's frame size)")
    p.add_argument("-h", "--help", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    from facefind_common.capture import parse_persons

    args, rest = build_parser().parse_known_args(argv)
    if args.help:
        build_parser().print_help()
        print()
        return emulator.main(["--help"])
    try:
        person = parse_persons(args.persons)[0]
        size = [int(v) for v in args.size.lower().split("x")] if args.size else [None, None]
    except ValueError as e:
        print(f"bad --persons or --size: {e}", file=sys.stderr)
        return 2
    frames = SimFrames(person, args.variant, *size, noise=args.noise, seed=args.noise_seed)
    try:
        return emulator.main([*rest, "--size", f"{frames.width}x{frames.height}"], frame_fn=frames)
    finally:
        frames.close()


if __name__ == "__main__":
    sys.exit(main())
