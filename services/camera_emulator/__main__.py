"""The emulated EVI-D70 camera over a pybullet scene: `python -m services.camera_emulator --persons 0`.

VISCA over UDP, TCP and serial-over-TCP, an MJPEG stream of what the camera sees (simcam.py); the emulator
itself is facefind_common.camera.emulator.
"""

import sys

from services.camera_emulator.simcam import main

if __name__ == "__main__":
    sys.exit(main())
