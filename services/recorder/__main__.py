"""python -m services.recorder: record the bus to MCAP (see services/recorder/recorder.py)."""

import sys

from .recorder import main

if __name__ == "__main__":
    sys.exit(main())
