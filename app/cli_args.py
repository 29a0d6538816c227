"""Arguments of every ``riskspace`` command checked: a user's mistake is one line.

The ``check_*`` helpers refuse wrong files before anything runs; :func:`run_command` turns what
a user's input can raise into ``riskspace CMD: what is wrong`` and exit code 2
(``RISKSPACE_DEBUG=1``: the traceback). Usage errors and ``type=`` checks: :mod:`app.usage`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from app.errors import RiskspaceError


def host_entry(text: str) -> str:
    """``--allow-host NAME[:PORT]``, checked as :class:`app.api.security.OriginPolicy` will."""
    from app.api.security import split_host

    if not text or split_host(text) is None:
        raise argparse.ArgumentTypeError(f"expected NAME or NAME:PORT, got {text!r}")
    return text


def _user_errors() -> tuple[type[BaseException], ...]:
    """What a user's input can raise: our own errors, an unreadable recording, the OS's file
    and socket errors."""
    from app.runtime.recording import RecordingError

    return RiskspaceError, RecordingError, OSError


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())  # one line, whatever the message


def run_command(name: str, fn, *args) -> int:
    """``fn(*args)``'s exit code; a user error -> ``riskspace NAME: message`` on stderr, 2."""
    try:
        return fn(*args)
    except KeyboardInterrupt:
        print(f"riskspace {name}: interrupted", file=sys.stderr)
        return 130
    except _user_errors() as exc:
        if os.environ.get("RISKSPACE_DEBUG"):
            raise
        print(f"riskspace {name}: {_one_line(exc)}", file=sys.stderr)
        return 2


def check_file_source(spec: str) -> None:
    """``file:PATH``: a file whose first lines hold a skel/1 frame (a wrong file is refused
    here, not played as silence)."""
    if not spec.startswith("file:"):
        return
    from app.errors import ParamError
    from app.skeleton.ndjson import NdjsonReader

    path = Path(spec[5:])
    if not path.is_file():
        raise ParamError("source", f"{path}: no such file (expected an NDJSON file of skel/1 frames)")
    errors: list[str] = []

    class _Enough(Exception):
        pass

    def bad(_reason, msg):
        errors.append(msg)
        if len(errors) >= 100:  # a hundred bad lines and no frame: the wrong file
            raise _Enough

    with open(path, "rb") as f:
        try:
            for _ in NdjsonReader(f, path.name, bad):
                return
        except _Enough:
            pass
    why = errors[0] if errors else "no frame in it"
    raise ParamError("source", f"{path}: not an NDJSON file of skel/1 frames ({why})")


def check_out_file(path, flag: str) -> None:
    """An output file's folder must exist and the path must not be a folder."""
    if not path:
        return
    p = Path(path)
    if p.is_dir():
        raise RiskspaceError(f"{flag} {p}: is a folder, expected a file name")
    if not p.parent.is_dir():
        raise RiskspaceError(f"{flag} {p}: folder {p.parent} does not exist")


def check_out_dir(path, flag: str) -> None:
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise RiskspaceError(f"{flag} {p}: is a file, expected a folder")
