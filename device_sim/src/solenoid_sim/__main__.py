"""``python -m solenoid_sim``: the ``solenoid-sim`` command line (:mod:`solenoid_sim.cli`)."""

import sys

from .cli import main

sys.exit(main())
