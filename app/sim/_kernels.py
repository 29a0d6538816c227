"""Compiled kernels of app.sim: the integrator's step (:mod:`app.sim.integrator`) and the
avoidability analysis's clearance scan (:mod:`app.sim.avoidability`)."""

from __future__ import annotations

import numpy as np
from numba import njit

from app.geometry._kernels import segment_distance_pair


@njit(cache=True, nogil=True)
def integrate_step(q, qd, qdd, dt, q_min, q_max, limits):
    """One zero-order-hold step of :func:`app.sim.integrator.integrate` (hard stops with ``limits``)."""
    n = q.shape[0]
    q_next = np.empty(n)
    qd_next = np.empty(n)
    h = 0.5 * dt * dt
    for i in range(n):
        q_next[i] = q[i] + qd[i] * dt + h * qdd[i]
        qd_next[i] = qd[i] + qdd[i] * dt
        if limits:
            if q_next[i] < q_min[i]:
                q_next[i] = q_min[i]
                if qd_next[i] < 0.0:
                    qd_next[i] = 0.0
            elif q_next[i] > q_max[i]:
                q_next[i] = q_max[i]
                if qd_next[i] > 0.0:
                    qd_next[i] = 0.0
    return q_next, qd_next


@njit(cache=True, fastmath=False, nogil=True, error_model="numpy")
def min_distance_kernel(ua, ub, ur, pa, pb, pr, cap, out):
    """out[u] = min(cap, min over p of the surface distance of capsule u to capsule p), with a
    bounding-sphere early-out (exact wherever the result is below ``cap``)."""
    U, P = ua.shape[0], pa.shape[0]
    for u in range(U):
        cx = 0.5 * (ua[u, 0] + ub[u, 0])
        cy = 0.5 * (ua[u, 1] + ub[u, 1])
        cz = 0.5 * (ua[u, 2] + ub[u, 2])
        hu = 0.5 * ((ub[u, 0] - ua[u, 0]) ** 2 + (ub[u, 1] - ua[u, 1]) ** 2 + (ub[u, 2] - ua[u, 2]) ** 2) ** 0.5 + ur[u]
        best = cap
        for p in range(P):
            qx = 0.5 * (pa[p, 0] + pb[p, 0])
            qy = 0.5 * (pa[p, 1] + pb[p, 1])
            qz = 0.5 * (pa[p, 2] + pb[p, 2])
            hp = 0.5 * ((pb[p, 0] - pa[p, 0]) ** 2 + (pb[p, 1] - pa[p, 1]) ** 2 + (pb[p, 2] - pa[p, 2]) ** 2) ** 0.5 + pr[p]
            lb = ((cx - qx) ** 2 + (cy - qy) ** 2 + (cz - qz) ** 2) ** 0.5 - hu - hp
            if lb >= best:
                continue
            d = segment_distance_pair(ua[u, 0], ua[u, 1], ua[u, 2], ub[u, 0], ub[u, 1], ub[u, 2],
                                      pa[p, 0], pa[p, 1], pa[p, 2], pb[p, 0], pb[p, 1], pb[p, 2], ur[u], pr[p])[0]
            if d < best:
                best = d
        out[u] = best
