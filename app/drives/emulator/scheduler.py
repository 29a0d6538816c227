"""The emulator's time: two threads and a timer heap.

* the **I/O thread** serves every port (no GIL hand-over between port threads on each command):
  it reads what the host wrote, runs the timed actions (a command executed once its last bit is
  on the wire, an answer sent at the line speed) and flushes asynchronous notifications;
* the **physics thread** integrates every motor at ~``physics_hz``; :meth:`Scheduler.advance`
  also runs before every command, so a command takes effect at the moment it is executed.

Both ask for SCHED_FIFO where permitted (the drives are hardware: they must not wait for the host
they emulate the drives of). :attr:`Scheduler.lock` guards the motors' state.
"""

from __future__ import annotations

import heapq
import math
import os
import select
import threading
import time


def realtime_thread() -> str:
    """SCHED_FIFO for the calling thread (Linux: per thread), above the engine and the streamer
    (priority 10): emulated hardware must not wait for the host it emulates the drives of."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        return "SCHED_FIFO"
    except (AttributeError, OSError, PermissionError):
        return "normal"


class Scheduler:
    """Runs the ports of :attr:`ports` (set before :meth:`start`) and their drives' physics."""

    def __init__(self, physics_hz: float = 1000.0, realtime: bool = True):
        self.lock = threading.RLock()
        self.ports: list = []
        self.physics_hz = physics_hz
        self.realtime = realtime
        self.priority: str | None = None  # what the I/O thread got
        self.physics_steps = 0
        self._phys_t: float | None = None
        self._stop = threading.Event()
        self._physics: threading.Thread | None = None
        self._io: threading.Thread | None = None
        self._timers: list = []  # heap of (due, seq, fn, arg), run by the I/O thread
        self._timer_seq = 0
        self._timer_lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)

    def start(self):
        self._io = threading.Thread(target=self._run_io, name="mcdc-emu-io", daemon=True)
        self._io.start()
        self._physics = threading.Thread(target=self._run_physics, name="mcdc-emu-physics", daemon=True)
        self._physics.start()

    def wake(self):
        """Make the I/O thread look again (a port closed, a notification queued)."""
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def at(self, due: float, fn, arg):
        """``fn(arg)`` on the I/O thread at ``due`` (time.monotonic)."""
        with self._timer_lock:
            self._timer_seq += 1
            heapq.heappush(self._timers, (due, self._timer_seq, fn, arg))

    def _run_io(self):
        self.priority = realtime_thread() if self.realtime else "normal"
        while not self._stop.is_set():
            fds = {p.master: p for p in self.ports if not p.unplugged}
            with self._timer_lock:
                due = self._timers[0][0] if self._timers else None
            timeout = 0.2 if due is None else max(0.0, min(0.2, due - time.monotonic()))
            try:
                r, _, _ = select.select([*fds, self._wake_r], [], [], timeout)
            except (OSError, ValueError):  # a port closed under us: rebuild the set
                continue
            if self._wake_r in r:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
            for fd in r:
                p = fds.get(fd)
                if p is not None and not p.unplugged:
                    p.on_readable()
            for p in self.ports:
                if p._async and not p.unplugged:
                    p.flush_async()
            now = time.monotonic()
            while True:
                with self._timer_lock:
                    if not self._timers or self._timers[0][0] > now:
                        break
                    _, _, fn, arg = heapq.heappop(self._timers)
                fn(arg)

    def advance(self, now: float):
        """Integrate every motor from the last physics time to ``now`` in steps of at most
        1 / physics_hz (caller holds the lock)."""
        if self._phys_t is None:
            self._phys_t = now
            return
        elapsed = now - self._phys_t
        if elapsed <= 0:
            return
        if elapsed > 0.5:  # a very long stall: do not replay it
            self._phys_t, elapsed = now - 0.5, 0.5
        n = max(1, math.ceil(elapsed * self.physics_hz - 1e-9))
        h, t0 = elapsed / n, self._phys_t
        drives = [d for p in self.ports for d in p.drives]
        for i in range(n):
            t = t0 + (i + 1) * h
            for d in drives:
                d.step(h, t)
        self._phys_t = now
        self.physics_steps += n

    def _run_physics(self):
        if self.realtime:
            realtime_thread()
        dt = 1.0 / self.physics_hz
        while not self._stop.is_set():
            time.sleep(dt)
            with self.lock:
                self.advance(time.monotonic())

    def close(self):
        """Stop both threads and close the wake pipe (the ports are the caller's)."""
        self._stop.set()
        self.wake()
        for t in (self._physics, self._io):
            if t is not None:
                t.join(1.0)
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
