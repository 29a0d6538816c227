"""``python -m app.drives.emulator``: the same as ``riskspace drives-emulator``."""

import sys

from app.drives.emulator.cli import emulator_main

sys.exit(emulator_main(sys.argv[1:]))
