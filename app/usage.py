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


def _parse(text: str, cast, what: str, ok, need: str):
    """``cast(text)`` if it parses and ``ok`` holds, else argparse's one-line type error."""
    try:
        v = cast(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"{need}, got {text!r}")
    return v


def positive_float(text: str) -> float:
    return _parse(text, float, "a number", lambda v: math.isfinite(v) and v > 0, "expected a positive number")


def positive_int(text: str) -> int:
    return _parse(text, int, "a whole number", lambda v: v > 0, "expected a positive whole number")


def port_number(text: str) -> int:
    """A TCP port 1..65535, or 0: the OS picks a free one (the command prints it)."""
    return _parse(text, int, "a port number", lambda v: 0 <= v < 65536, "a port is 1..65535 (0: a free one)")
