"""``python -m solenoid_protocol``: the same as the ``solenoid-protocol`` command."""

import sys

from .cli import main

sys.exit(main())
