"""python -m services.liveview: the running system in Foxglove over a WebSocket (services/liveview/liveview.py)."""

import sys

from facefind_common.utils.cliargs import guarded_main
from services.liveview.liveview import main

if __name__ == "__main__":
    sys.exit(guarded_main("python -m services.liveview", main))
