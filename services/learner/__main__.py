"""python -m services.learner: the DQN learner on a Zenoh network."""

import sys

from facefind_common.utils.cliargs import guarded_main
from services.learner.learner import main

if __name__ == "__main__":
    sys.exit(guarded_main("python -m services.learner", main))
