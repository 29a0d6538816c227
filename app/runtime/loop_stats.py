"""Loop statistics: jitter (tick start vs deadline), compute time and overruns, and the sleep that
paces the real-time loop."""

from __future__ import annotations

import time
from collections import deque

import numpy as np


def sleep_until(deadline: float):
    """Sleep (releasing the GIL) until the deadline. No spinning: a spinning loop would hold the
    GIL and starve the skeleton and snapshot threads; Linux wakes us within ~0.1 ms."""
    rem = deadline - time.perf_counter()
    if rem > 0:
        time.sleep(rem)


class LoopStats:
    """Jitter (tick start vs deadline), compute time and overruns over the last ~2 s."""

    def __init__(self, window: int = 2000):
        self.jitter = deque(maxlen=window)
        self.compute = deque(maxlen=window)
        self.overruns = 0  # ticks that started a full period late or computed longer than a period
        self.late = 0
        self.long = 0
        self.ticks = 0

    def add(self, late_s: float, compute_s: float, period_s: float):
        self.ticks += 1
        self.jitter.append(late_s)
        self.compute.append(compute_s)
        late, long = late_s > period_s, compute_s > period_s
        self.late += late
        self.long += long
        if late or long:
            self.overruns += 1

    def summary(self, rate_hz: float, realtime: bool) -> dict:
        if not self.compute:
            return {"rate_hz": rate_hz, "realtime": realtime, "ticks": 0, "overruns": 0}
        j = np.abs(np.asarray(self.jitter)) * 1e6
        c = np.asarray(self.compute) * 1e6
        return {
            "rate_hz": rate_hz,
            "realtime": realtime,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "late_ticks": self.late,
            "long_ticks": self.long,
            "jitter_us_p50": float(np.percentile(j, 50)),
            "jitter_us_p99": float(np.percentile(j, 99)),
            "jitter_us_max": float(j.max()),
            "tick_us_p50": float(np.percentile(c, 50)),
            "tick_us_p99": float(np.percentile(c, 99)),
        }
