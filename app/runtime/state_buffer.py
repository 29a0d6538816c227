"""The loop's newest robot state for readers at any rate (the drive streamer at 200 Hz), in one
flat float64 buffer guarded by a sequence counter (a seqlock): never a torn vector, never a lock."""

from __future__ import annotations

import numpy as np

from app.errors import RiskspaceError


class RobotStateBuffer:
    """The loop's newest q, qd in a flat float64 buffer with a sequence counter (a seqlock), so a
    reader in another thread or process (the drive streamer) never sees a torn vector. In the
    engine's process it is a plain array; :class:`~app.runtime.process.EngineProcess` gives the
    child a shared-memory one."""

    def __init__(self, n: int, buf=None):
        self.n = n
        self._raw = buf if buf is not None else np.zeros(4 + 2 * n)
        self._a = np.frombuffer(self._raw, dtype=np.float64) if buf is not None else self._raw

    @staticmethod
    def size(n: int) -> int:
        return 4 + 2 * n

    def write(self, tick: int, t_s: float, q, qd, stale: bool):
        a, n = self._a, self.n
        a[0] += 1.0  # odd: writing
        a[1], a[2], a[3] = tick, t_s, 1.0 if stale else 0.0
        a[4 : 4 + n] = q
        a[4 + n : 4 + 2 * n] = qd
        a[0] += 1.0  # even: consistent

    def read(self) -> dict:
        a, n = self._a, self.n
        for _ in range(1000):
            s0 = a[0]
            if s0 % 2 == 0:
                snap = a.copy()
                if a[0] == s0:
                    return {"tick": int(snap[1]), "t_s": float(snap[2]), "stale_braking": bool(snap[3]),
                            "q": snap[4 : 4 + n].copy(), "qd": snap[4 + n :].copy(), "seq": int(s0)}
        raise RiskspaceError("robot state buffer kept changing under the reader")
