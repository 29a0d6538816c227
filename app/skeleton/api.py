"""The API source: frames pushed by ``POST /api/skeleton``, validated and delivered in the
caller's thread."""

from __future__ import annotations

import threading
import time

from app.skeleton.format import MAX_FRAME_BYTES, FrameError, RejectCounter, parse_frame
from app.skeleton.frame import SkeletonFrame
from app.skeleton.intake import Intake
from app.skeleton.source_base import _Delivering


class ApiSource(_Delivering):
    """Frames pushed by the HTTP API (``POST /api/skeleton``): :meth:`push` validates, counts
    and delivers in the caller's thread, and raises :class:`FrameError` (after counting it) on
    a bad body (also ``duplicate_t`` / ``out_of_order``: ``t`` not newer than the last accepted
    frame of the same sensor, forgotten after :data:`~app.skeleton.intake.FORGET_AFTER_S` of
    silence). An exception raised by the sink propagates to the caller."""

    kind = "api"

    def __init__(self, sink, rejects: RejectCounter | None = None, max_bytes: int = MAX_FRAME_BYTES):
        super().__init__(sink, rejects)
        self.max_bytes = int(max_bytes)
        self._order = Intake(self._deliver, self.rejects, max_rate_hz=None)
        self._order_lock = threading.Lock()  # push() may be called from several server threads

    def start(self) -> "ApiSource":
        return self

    def stop(self, timeout_s: float = 0.0) -> None:
        pass

    def push(self, body: bytes | str | dict) -> SkeletonFrame:
        received = time.monotonic()
        try:
            if not isinstance(body, (bytes, bytearray, memoryview, str, dict)):
                raise FrameError("bad_json", f"expected a JSON object (bytes, str or dict), got {type(body).__name__}")
            frame = parse_frame(body, max_bytes=self.max_bytes)
        except FrameError as exc:
            self._reject(exc)
            raise
        with self._order_lock:
            err = self._order.order_error(frame.sensor, frame.t_s, received)
            if err is not None:
                self._reject(err)
                raise err
            st = self._order._stream(frame.sensor, received)
            if st is not None:
                st.last_t, st.last_seen_s = frame.t_s, received
        self.rejects.accept()
        self.frames += 1
        self.last_received_s = received
        self._sink(frame, received)
        return frame


__all__ = ["ApiSource"]
