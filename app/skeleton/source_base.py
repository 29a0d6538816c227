"""What every skeleton source is: a sink it delivers to, the counters, and (for the sources
that receive in a thread) one threaded base with an injectable clock.

Every source delivers :class:`~app.skeleton.frame.SkeletonFrame` objects to a sink callable
``sink(frame, received_s)`` (``received_s``: the source's clock at receipt, :func:`time.monotonic`
unless one is injected) and counts what it refuses in a
:class:`~app.skeleton.format.RejectCounter` (reasons: the :data:`~app.skeleton.format.REASONS`
of :func:`~app.skeleton.format.parse_frame` -- including ``body_size``, ``duplicate_t`` and
``out_of_order`` -- the drops of the bounded intake, :data:`~app.skeleton.format.DROP_REASONS`
(``superseded``, ``rate``, ``not_allowed``, ``senders``; see :mod:`app.skeleton.intake`), plus
the source-level codes ``osc_parse``, ``osc_address``, ``osc_joint``, ``osc_value``, ``io`` and
``internal``). Every frame handed to the sink is counted with ``rejects.accept()``, every
datagram or frame that is not by exactly one reason. The thread-backed sources share one base,
:class:`_ThreadedSource` (start / stop / running / run, an injectable clock), and never let an
exception escape their loop: bad input is counted, an exception raised by the sink is logged
and counted in the source's ``sink_errors``, and the loop goes on.
"""

from __future__ import annotations

import logging
import threading
import time

from app.errors import ParamError
from app.skeleton.format import RejectCounter
from app.skeleton.frame import SkeletonFrame

log = logging.getLogger(__name__)


class _Delivering:
    """Sink call + counters shared by all sources."""

    kind = "source"

    def __init__(self, sink, rejects: RejectCounter | None):
        if not callable(sink):
            raise ParamError("sink", f"must be callable sink(frame, received_s), got {sink!r}")
        self._sink = sink
        self.rejects = rejects if rejects is not None else RejectCounter()
        self.frames = 0  # frames delivered
        self.sink_errors = 0
        self.last_received_s: float | None = None

    def _deliver(self, frame: SkeletonFrame, received_s: float) -> None:
        """Count and hand over one accepted frame; a failing sink is logged, never raised."""
        self.rejects.accept()
        self.frames += 1
        self.last_received_s = received_s
        try:
            self._sink(frame, received_s)
        except Exception:  # noqa: BLE001  (a source thread must survive its consumer)
            self.sink_errors += 1
            log.exception("%s: the sink raised on a frame (ignored)", self.kind)

    def _reject(self, reason, message: str | None = None) -> None:
        try:
            self.rejects.reject(reason, message)
        except Exception:  # noqa: BLE001
            log.exception("%s: reject counter failed", self.kind)

    def stats(self) -> dict:
        return {"kind": self.kind, "frames": self.frames, "sink_errors": self.sink_errors,
                "last_received_s": self.last_received_s}


class _ThreadedSource(_Delivering):
    """A source whose receiving loop, :meth:`_run`, runs in one daemon thread.

    It owns :meth:`start` / :meth:`stop` / :attr:`running` (and :meth:`run`, the same loop in
    the caller's thread) and the safe-run wrapper: whatever escapes :meth:`_run` is logged and
    counted as ``internal``, never raised. A subclass writes
    :meth:`_run` (it ends when :attr:`_stop` is set), and where it needs them :meth:`_wake`
    (make a blocked loop see the stop), :meth:`_close` (release the socket, after the thread
    ended) and :meth:`_finished` (run in the thread as it ends).

    ``clock``: the source's clock (``received_s``, rate limits, pacing; tests inject one).
    ``sleep``: ``sleep(seconds)``, a pause on that clock (a test clock advances itself there);
    None: a real-time wait that :meth:`stop` interrupts."""

    def __init__(self, sink, rejects: RejectCounter | None, *, clock=time.monotonic, sleep=None):
        super().__init__(sink, rejects)
        if not callable(clock):
            raise ParamError("clock", f"must be callable clock() -> seconds, got {clock!r}")
        if sleep is not None and not callable(sleep):
            raise ParamError("sleep", f"must be callable sleep(seconds) or None, got {sleep!r}")
        self._clock = clock
        self._sleep = sleep
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _thread_name(self) -> str:
        return f"{self.kind}-source:{self._where()}"

    def _where(self) -> str:
        """What the thread's name says after the kind: the port, the file."""
        return ""

    def start(self):
        if self._thread is None:
            self._thread = threading.Thread(target=self._run_safe, name=self._thread_name(), daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._wake()
            self._thread.join(timeout_s)
            self._thread = None
        self._close()

    def run(self):
        """Run the receiving loop in the calling thread until it ends (what :meth:`start` runs in
        its thread, with the same safe-run wrapper): a file replayed headless, or a test that
        drives the source on an injected clock with no thread at all. :meth:`stop` (from the
        sink, say) ends it."""
        if self._thread is not None:
            raise RuntimeError(f"{self.kind} source {self._where()}: already started in a thread")
        self._run_safe()
        return self

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _pause(self, seconds: float) -> bool:
        """Wait ``seconds`` on the source's clock; True if :meth:`stop` was called."""
        if self._sleep is None:
            return self._stop.wait(seconds)
        self._sleep(seconds)
        return self._stop.is_set()

    def _run_safe(self) -> None:
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001  (a source thread never dies with an exception)
            log.exception("%s source %s: the loop failed", self.kind, self._where())
            self._reject("internal", f"{self.kind} source {self._where()} failed: {type(exc).__name__}: {exc}")
        finally:
            self._finished()

    def _run(self) -> None:
        raise NotImplementedError

    def _wake(self) -> None:
        """Called by :meth:`stop` (after :attr:`_stop` is set) before it joins the thread."""

    def _close(self) -> None:
        """Called by :meth:`stop` once the thread has ended (or was never started)."""

    def _finished(self) -> None:
        """Called in the thread as :meth:`_run` ends, however it ends."""

