"""The shipped weights on the camera emulator, no training: `--weights pretrained:ptz` finds from held-out starts.

    .venv/bin/python bench/pretrained_find.py [--finds 40] [--capture data/captures/ptz-<person 0>.mcap]
    .venv/bin/python bench/pretrained_find.py --noise 8 --variant 1    # the emulator's strongest noise, other light

Starts the emulator with the pybullet scene (`services.camera_emulator`, person 0, variant 0, 780x480,
sensor noise 1 (--variant, --noise), JPEG 90, VISCA over UDP and TCP), a Bridge acting with pretrained:ptz, and
for each of `--finds` held-out start poses of the capture points the camera there from another controller
(raw VISCA over TCP) and asks the bridge for one find (at most 20 steps). Prints the emulator's success and steps and,
for the same starts, what the same policy does on the replay capture (and the BFS oracle).
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    from facefind_common.camera import visca
    from facefind_common.camera.driver import DriverConfig, PTZCamera
    from facefind_common.camera.frames import Grabber
    from facefind_common.envs.env import make_replay_env
    from facefind_common.rl.evaluate import evaluate
    from facefind_common.rl.pretrained import greedy, load_network
    from facefind_common.rl.train import default_capture
    from facefind_common.runtime.actor import ActorConfig
    from facefind_common.transport import bus
    from services.ptz_bridge.bridge import Bridge, CameraWorld, WorldConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--finds", type=int, default=40)
    p.add_argument("--capture", type=Path, default=None, help="ptz capture of person 0, variant 0 (default: rendered)")
    p.add_argument("--weights", default="pretrained:ptz")
    p.add_argument("--noise", type=int, default=1, help="the emulator's sensor noise, +- grey levels (at most 8)")
    p.add_argument("--variant", type=int, choices=[0, 1], default=0, help="capture variant the emulator renders")
    args = p.parse_args()
    env = make_replay_env(args.capture or default_capture("ptz", (0,), (args.variant,)), persons=[0],
                          variants=[args.variant])
    starts = np.random.default_rng(1234).choice(env.start_ids("eval"), size=args.finds, replace=False)
    ref = evaluate(env, greedy(load_network(args.weights)), starts=starts)
    cam = subprocess.Popen([sys.executable, "-m", "services.camera_emulator", "--persons", "0", "--serial-port",
                            "-1", "--tcp-port", "0", "--udp-port", "0", "--http-port", "0", "--time-scale", "0.05",
                            "--jpeg-quality", "90", "--run-for", "600",
                            "--noise", str(args.noise), "--variant", str(args.variant)],
                           cwd=REPO, stdout=subprocess.PIPE, text=True)
    t0 = time.perf_counter()
    outcomes, steps = [], []
    try:
        ready, _, _ = select.select([cam.stdout], [], [], 60.0)
        if not ready:
            raise RuntimeError("simcam printed no URLs within 60 s")
        urls = json.loads(cam.stdout.readline())

        def point_camera(pan: int, tilt: int) -> None:  # another controller: absolute move, ACK + completion
            host, port = urls["tcp"].removeprefix("visca-tcp://").split(":")
            framer, got = visca.PacketFramer(), []
            with socket.create_connection((host, int(port)), timeout=10.0) as sock:
                sock.sendall(visca.encode(visca.AbsolutePosition(pan, tilt, 0x18, 0x17)))
                while len(got) < 2:
                    data = sock.recv(64)
                    if not data:
                        raise RuntimeError("the emulator closed the VISCA link")
                    got.extend(framer.feed(data))

        with bus.open_session("peer", listen=["tcp/127.0.0.1:0"]) as session:
            world = CameraWorld(PTZCamera(urls["udp"], config=DriverConfig(ack_timeout_s=2.0)),
                                Grabber(urls["mjpeg"]), WorldConfig())
            bridge = Bridge(ActorConfig(rig="ptz", actor_id="bridge", env="camera", weights=args.weights), session,
                            world)
            try:
                for start in starts:
                    point_camera(*world.units[int(start)])
                    reply = bridge.find(20)
                    outcomes.append(reply["outcome"])
                    steps.append(reply["steps"])
            finally:
                bridge.close()
    finally:
        cam.terminate()
        cam.wait(10)
    success = np.mean([o == "success" for o in outcomes])
    print(f"emulator (variant {args.variant}, noise {args.noise}), {args.weights}: {len(outcomes)} finds, "
          f"success {success:.2f}, "
          f"steps {np.mean(steps):.2f}, aborted {outcomes.count('aborted')}; replay capture, same starts: success "
          f"{ref.success_rate:.2f}, steps {ref.avg_steps:.2f}, BFS oracle {ref.oracle_steps:.2f} "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
