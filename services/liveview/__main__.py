"""python -m services.liveview: the running system in Foxglove over a WebSocket (services/liveview/liveview.py)."""

import sys

from facefind_common.ops.cliargs import guarded_main

from .liveview import main

if __name__ == "__main__":
    sys.exit(guarded_main("python -m services.liveview", main))
