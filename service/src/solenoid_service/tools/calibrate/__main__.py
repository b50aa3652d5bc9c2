"""``python -m solenoid_service.tools.calibrate``: the same as the ``solenoid-calibrate`` script."""

import sys

from . import main

sys.exit(main())
