"""The link between the loop and the drives, in one flat float64 buffer (shared memory when the
loop runs in its own process):

* out — the loop's newest robot state for readers at any rate (the drive streamer at 200 Hz),
  guarded by a sequence counter (a seqlock): never a torn vector, never a lock;
* in — the drives' ``armed`` flag, one slot only the drives' arming path writes
  (:func:`app.drives.hardware.HardwareInterface.on_activate` raises it before the bumpless
  ``sync_to``, ``on_deactivate`` lowers it after the safe stop). The loop's command handling reads
  it and refuses reset, step, scenario, task and controller while it is up (app.runtime.engine):
  the guard holds inside the engine, not only in the API and the UI that check before sending.
"""

from __future__ import annotations

import numpy as np

from app.errors import RiskspaceError

_SEQ, _TICK, _T, _STALE, _HEAD = 0, 1, 2, 3, 4  # then q (n), qd (n), then the armed flag


class RobotStateBuffer:
    """The loop's newest q, qd in a flat float64 buffer with a sequence counter (a seqlock), so a
    reader in another thread or process (the drive streamer) never sees a torn vector, and the
    drives' armed flag after it. In the engine's process it is a plain array;
    :class:`~app.runtime.process.EngineProcess` gives the child a shared-memory one."""

    def __init__(self, n: int, buf=None):
        self.n = n
        self._raw = buf if buf is not None else np.zeros(self.size(n))
        self._a = np.frombuffer(self._raw, dtype=np.float64) if buf is not None else self._raw
        self._armed_at = _HEAD + 2 * n

    @staticmethod
    def size(n: int) -> int:
        return _HEAD + 2 * n + 1

    def write(self, tick: int, t_s: float, q, qd, stale: bool):
        a, n = self._a, self.n
        a[_SEQ] += 1.0  # odd: writing
        a[_TICK], a[_T], a[_STALE] = tick, t_s, 1.0 if stale else 0.0
        a[_HEAD : _HEAD + n] = q
        a[_HEAD + n : _HEAD + 2 * n] = qd
        a[_SEQ] += 1.0  # even: consistent

    def read(self) -> dict:
        a, n = self._a, self.n
        for _ in range(1000):
            s0 = a[_SEQ]
            if s0 % 2 == 0:
                snap = a[: _HEAD + 2 * n].copy()
                if a[_SEQ] == s0:
                    return {"tick": int(snap[_TICK]), "t_s": float(snap[_T]), "stale_braking": bool(snap[_STALE]),
                            "q": snap[_HEAD : _HEAD + n].copy(), "qd": snap[_HEAD + n :].copy(), "seq": int(s0)}
        raise RiskspaceError("robot state buffer kept changing under the reader")

    # the drives' side: one aligned 8-byte store, read by the loop between two ticks
    @property
    def armed(self) -> bool:
        return self._a[self._armed_at] != 0.0

    def set_armed(self, armed: bool) -> None:
        self._a[self._armed_at] = 1.0 if armed else 0.0
