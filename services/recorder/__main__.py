"""python -m services.recorder: record the bus to MCAP (see services/recorder/recorder.py)."""

import sys

from facefind_common.utils.cliargs import guarded_main
from services.recorder.recorder import main

if __name__ == "__main__":
    sys.exit(guarded_main("python -m services.recorder", main))
