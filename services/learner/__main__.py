"""python -m services.learner: the DQN learner on a Zenoh network."""

import sys

from .learner import main

if __name__ == "__main__":
    sys.exit(main())
