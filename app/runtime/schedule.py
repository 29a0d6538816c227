"""Frames on the tick clock: what makes a headless run a function of its inputs.

A headless run (``record --source file:...``, ``evaluate``, tests) applies frame k of a file at
the tick of its timestamp,

    tick_k = start_tick + round((t_k - t_0) / dt),

instead of when a reader thread happens to hand it over. The loop then runs as fast as the CPU
allows and the result no longer depends on machine load: the same command gives the same report
bit for bit, on an idle or a busy machine (DESIGN §8, "one clock: ticks"). Frames whose ``t``
does not increase are refused (``out_of_order``) as the live intake refuses them.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path

from app.errors import ParamError
from app.skeleton.format import RejectCounter
from app.skeleton.frame import SkeletonFrame
from app.skeleton.ndjson import read_ndjson


@dataclass(frozen=True)
class FrameSchedule:
    """Frames sorted by the tick at which they are applied (``ticks[i]`` for ``frames[i]``)."""

    ticks: tuple[int, ...]
    frames: tuple[SkeletonFrame, ...]
    source: str = "file"

    @classmethod
    def from_frames(cls, frames, dt_s: float, start_tick: int = 0, source: str = "file",
                    rejects: RejectCounter | None = None) -> "FrameSchedule":
        """Place already-validated frames on the tick clock of period ``dt_s``; the first frame
        lands at ``start_tick``. A frame whose ``t`` is not after the previous one is refused."""
        if not dt_s > 0:
            raise ParamError("dt_s", f"must be > 0, got {dt_s!r}")
        ticks, kept, t0, last = [], [], None, None
        for f in frames:
            if last is not None and not f.t_s > last:
                if rejects is not None:
                    rejects.reject("out_of_order", f"t = {f.t_s!r} s does not follow {last!r} s")
                continue
            if t0 is None:
                t0 = f.t_s
            last = f.t_s
            ticks.append(start_tick + int(round((f.t_s - t0) / dt_s)))
            kept.append(f)
        return cls(tuple(ticks), tuple(kept), source)

    @classmethod
    def from_ndjson(cls, path, dt_s: float, start_tick: int = 0, rejects: RejectCounter | None = None) -> "FrameSchedule":
        """Read an NDJSON file of ``skel/1`` frames (blank lines and ``#`` comments skipped; bad
        lines counted in ``rejects`` and skipped, as the live file source does)."""
        path = Path(path)
        if not path.is_file():
            raise ParamError("path", f"{path}: no such file (expected an NDJSON file of skel/1 frames)")
        return cls.from_frames(read_ndjson(path, rejects), dt_s, start_tick, f"file:{path}", rejects)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def last_tick(self) -> int:
        return self.ticks[-1] if self.ticks else 0

    def due(self, start: int, tick: int) -> tuple[int, list[SkeletonFrame]]:
        """Frames from index ``start`` whose tick is ``<= tick``: ``(next start, frames)``."""
        end = bisect_right(self.ticks, tick, lo=start)
        return end, list(self.frames[start:end])

