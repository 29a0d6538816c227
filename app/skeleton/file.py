"""The file source: an NDJSON file of ``skel/1`` frames (read by :mod:`app.skeleton.ndjson`)
replayed at the pace of their ``t`` stamps, or as fast as possible, optionally looped."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from pathlib import Path

from app.errors import ParamError
from app.skeleton.format import RejectCounter
from app.skeleton.intake import Intake
from app.skeleton.ndjson import NdjsonReader
from app.skeleton.source_base import _ThreadedSource


class FileSource(_ThreadedSource):
    """Replays an NDJSON file of ``skel/1`` frames (one per line; blank lines and lines starting
    with ``#`` skipped) in a daemon thread (or in the caller's: :meth:`run`).

    ``realtime``: frame k is delivered ``(t_k - t_0) / speed`` seconds after the first;
    otherwise as fast as possible. A frame whose ``t`` is not newer than the last accepted one
    of its sensor is refused (``duplicate_t`` / ``out_of_order``, counted with its line).
    ``loop``: start again at the end; pass n's stamps are shifted by n x (file duration + one mean frame
    period) so ``t`` keeps increasing (the frame's ``t_s`` is the only field changed). Invalid
    lines are counted (message ``NAME:LINE: ...``) and skipped by the one NDJSON reader,
    :class:`~app.skeleton.ndjson.NdjsonReader` (a line longer than
    :data:`~app.skeleton.format.MAX_FRAME_BYTES` is ``oversized``, never read into memory whole).
    :attr:`done` is set when the replay has finished (never while looping, unless a pass had no
    valid frame). ``clock`` / ``sleep``: the pacing's clock and pause
    (:class:`~app.skeleton.source_base._ThreadedSource`; ``received_s`` is read on that clock too)."""

    kind = "file"

    def __init__(self, path, sink, rejects: RejectCounter | None = None, realtime: bool = True, loop: bool = False,
                 speed: float = 1.0, *, clock=time.monotonic, sleep=None):
        super().__init__(sink, rejects, clock=clock, sleep=sleep)
        self.path = Path(path)
        if not self.path.is_file():
            raise ParamError("path", f"{self.path}: no such file (expected an NDJSON file of skel/1 frames)")
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not (math.isfinite(speed) and 0 < speed <= 1000):
            raise ParamError("speed", f"must be in (0, 1000], got {speed!r}")
        self.realtime = bool(realtime)
        self.loop = bool(loop)
        self.speed = float(speed)
        self.lines = 0
        self.passes = 0
        self.done = threading.Event()
        self._order = Intake(self._deliver, self.rejects, max_rate_hz=None, forget_after_s=math.inf)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the replay has finished; True if it has."""
        return self.done.wait(timeout_s)

    def _where(self) -> str:
        return self.path.name

    def _finished(self) -> None:
        self.done.set()

    def _run(self) -> None:
        wall0 = t_ref = None
        offset = 0.0
        while not self._stop.is_set():
            first_t = last_t = None
            valid = 0
            try:
                f = open(self.path, "rb")
            except OSError as exc:
                self._reject("io", f"cannot open {self.path}: {exc}")
                return
            lines0 = self.lines
            with f:
                reader = NdjsonReader(f, self.path.name, self._reject)
                for lineno, frame in reader:
                    self.lines = lines0 + reader.lines
                    if self._stop.is_set():
                        return
                    valid += 1
                    t_file = frame.t_s
                    if first_t is None:
                        first_t = t_file
                    last_t = t_file
                    if offset:
                        frame = dataclasses.replace(frame, t_s=t_file + offset)
                    err = self._order.order_error(frame.sensor, frame.t_s, 0.0)
                    if err is not None:
                        self._reject(err.reason, f"{self.path.name}:{lineno}: {err}")
                        continue
                    if self.realtime:
                        if wall0 is None:
                            wall0, t_ref = self._clock(), frame.t_s
                        delay = wall0 + (frame.t_s - t_ref) / self.speed - self._clock()
                        if delay > 0 and self._pause(delay):
                            return
                    now = self._clock()
                    self._order.offer(frame.sensor, frame.t_s, frame, now)
                    self._order.deliver_due(now, force=True)
                self.lines = lines0 + reader.lines
            self.passes += 1
            if not self.loop or valid == 0:
                return
            period = (last_t - first_t) / (valid - 1) if valid > 1 and last_t > first_t else 1.0 / 30.0
            offset += max(last_t - first_t, 0.0) + period


__all__ = ["FileSource"]
