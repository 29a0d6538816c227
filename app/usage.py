"""Usage errors of every ``riskspace`` command in one line, and ``type=`` checks of values.

:class:`OneLineParser` reports a usage error as ``riskspace CMD: MESSAGE (see riskspace CMD --help)``
on stderr with exit code 2 (argparse would print the whole usage block first); the ``type=``
helpers refuse values that make no sense before anything starts. A ground-floor module: every
command's parser (the CLI's, ``calibrate``'s, ``drives-emulator``'s) may use it.
"""

from __future__ import annotations

import argparse
import math
import sys


class OneLineParser(argparse.ArgumentParser):
    def error(self, message: str):
        print(f"{self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}")
    return v


def port_number(text: str) -> int:
    """A TCP port 1..65535, or 0: the OS picks a free one (the command prints it)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= v < 65536:
        raise argparse.ArgumentTypeError(f"a port is 1..65535 (0: a free one), got {v}")
    return v
