"""Loop statistics: jitter (tick start vs deadline), compute time and overruns, and the sleep that
paces the real-time loop."""

from __future__ import annotations

import time

import numpy as np


def sleep_until(deadline: float):
    """Sleep (releasing the GIL) until the deadline. No spinning: a spinning loop would hold the
    GIL and starve the skeleton and snapshot threads; Linux wakes us within ~0.1 ms."""
    rem = deadline - time.perf_counter()
    if rem > 0:
        time.sleep(rem)


class LoopStats:
    """Jitter (tick start vs deadline), compute time and overruns over the last ``window`` ticks.

    Two fixed float arrays used as rings: ``add`` is two stores in the loop, and ``summary``
    (30 Hz, off the loop thread when live) reads them without converting containers."""

    def __init__(self, window: int = 2000):
        self.window = int(window)
        self._jitter = np.zeros(self.window)
        self._compute = np.zeros(self.window)
        self._i = 0
        self.overruns = 0  # ticks that started a full period late or computed longer than a period
        self.late = 0
        self.long = 0
        self.ticks = 0

    def add(self, late_s: float, compute_s: float, period_s: float):
        i = self._i
        self._jitter[i] = late_s
        self._compute[i] = compute_s
        self._i = i + 1 if i + 1 < self.window else 0
        self.ticks += 1
        late, long = late_s > period_s, compute_s > period_s
        self.late += late
        self.long += long
        if late or long:
            self.overruns += 1

    def summary(self, rate_hz: float, realtime: bool) -> dict:
        n = min(self.ticks, self.window)
        if n == 0:
            return {"rate_hz": rate_hz, "realtime": realtime, "ticks": 0, "overruns": 0}
        j = np.abs(self._jitter[:n]) * 1e6
        c = self._compute[:n] * 1e6
        jp = np.percentile(j, (50, 99))
        cp = np.percentile(c, (50, 99))
        return {
            "rate_hz": rate_hz,
            "realtime": realtime,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "late_ticks": self.late,
            "long_ticks": self.long,
            "jitter_us_p50": float(jp[0]),
            "jitter_us_p99": float(jp[1]),
            "jitter_us_max": float(j.max()),
            "tick_us_p50": float(cp[0]),
            "tick_us_p99": float(cp[1]),
        }
