"""Kinematic double integrator of the arm (the position-controlled robot of §3).

The acceleration is held over the tick (zero-order hold, as the control loop delivers it), so the
exact solution over one step is ``q+ = q + qd dt + qdd dt^2 / 2``, ``qd+ = qd + qdd dt``.
Hard joint stops: a joint pushed past its limit stops there (its velocity into the stop zeroed);
the joint-limit risk rows normally keep the arm far from this. The step itself is compiled
(app.sim._kernels.integrate_step).
"""

from __future__ import annotations

import numpy as np

from app.sim._kernels import integrate_step


_NONE = np.zeros(0)


def integrate(q, qd, qdd, dt_s: float, q_min=None, q_max=None) -> tuple[np.ndarray, np.ndarray]:
    if q_min is None:
        return integrate_step(q, qd, qdd, float(dt_s), _NONE, _NONE, False)
    return integrate_step(q, qd, qdd, float(dt_s), q_min, q_max, True)
