"""NDJSON files of ``skel/1`` frames: the one reader of every file path (the live
:class:`~app.skeleton.file.FileSource`, the headless :mod:`app.runtime.schedule`, the motion
library of :mod:`app.sim.motions`).

One frame per line; blank lines and lines starting with ``#`` are skipped. A bad line is
counted by its reason (message ``NAME:LINE: ...``) and skipped, never fatal; a line longer than
:data:`~app.skeleton.format.MAX_FRAME_BYTES` is ``oversized`` and skipped without being read
into memory whole.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

from app.skeleton.format import MAX_FRAME_BYTES, FrameError, RejectCounter, parse_frame
from app.skeleton.frame import SkeletonFrame


class NdjsonReader:
    """The valid frames of an open binary NDJSON file ``f``, as ``(line number, frame)`` pairs
    in file order. ``name`` heads the messages (``NAME:LINE: ...``); ``reject(reason, message)``
    is called once per bad line (None: not counted). :attr:`lines`: the lines read so far
    (blank, comment and bad ones too)."""

    def __init__(self, f, name: str, reject: Callable[[str, str], None] | None = None):
        self._f = f
        self.name = name
        self._reject = reject
        self.lines = 0

    def __iter__(self) -> Iterator[tuple[int, SkeletonFrame]]:
        limit = MAX_FRAME_BYTES + 2  # a line that long without its newline is too long whatever follows
        readline = self._f.readline
        while True:
            raw = readline(limit)
            if not raw:
                return
            self.lines += 1
            if len(raw) >= limit and not raw.endswith(b"\n"):
                while True:  # skip the rest of the line
                    more = readline(limit)
                    if not more or more.endswith(b"\n"):
                        break
                self._bad("oversized", f"line longer than {MAX_FRAME_BYTES} bytes")
                continue
            line = raw.strip()
            if not line or line.startswith(b"#"):
                continue
            try:
                frame = parse_frame(line)
            except FrameError as exc:
                self._bad(exc.reason, str(exc))
                continue
            yield self.lines, frame

    def _bad(self, reason: str, why: str) -> None:
        if self._reject is not None:
            self._reject(reason, f"{self.name}:{self.lines}: {why}")


def read_ndjson(path, rejects: RejectCounter | None = None) -> Iterator[SkeletonFrame]:
    """Yield the valid frames of the NDJSON file at ``path`` in order, each counted as accepted
    in ``rejects``; bad lines are counted there too, never fatal."""
    path = Path(path)
    with open(path, "rb") as f:
        for _, frame in NdjsonReader(f, path.name, None if rejects is None else rejects.reject):
            if rejects is not None:
                rejects.accept()
            yield frame


__all__ = ["NdjsonReader", "read_ndjson"]
