"""Argument parsing shared by every ``riskspace`` command: a user's mistake is one line.

:class:`OneLineParser` reports a usage error as ``riskspace CMD: MESSAGE (riskspace CMD --help)``
on stderr with exit code 2 (argparse would print the whole usage block first); the ``type=``
helpers refuse values that make no sense before anything starts.
"""

from __future__ import annotations

import argparse
import math
import sys


class OneLineParser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D102 - argparse's hook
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


def host_entry(text: str) -> str:
    """``--allow-host NAME[:PORT]``, checked as :class:`app.api.security.OriginPolicy` will."""
    from app.api.security import split_host

    if not text or split_host(text) is None:
        raise argparse.ArgumentTypeError(f"expected NAME or NAME:PORT, got {text!r}")
    return text
