"""python -m services.learner: the DQN learner on a Zenoh network."""

import sys

from facefind_common.ops.cliargs import guarded_main

from .learner import main

if __name__ == "__main__":
    sys.exit(guarded_main("python -m services.learner", main))
