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


@njit(cache=True, nogil=True)
def closed_loop_tail(q, qd, qdd, dt, q_min, q_max, limits, inv_v, inv_a):
    """The closed loop's step after the controller (app.sim.closed_loop), in one call:
    :func:`integrate_step`, and the run report's per-tick measures of the command
    (app.sim.report.ReportAccumulator): ``|q̇|`` (before the step), ``max|q̈_i|``,
    ``max|q̇⁺_i| / q̇_max,i`` and ``max|q̈_i| / q̈_max,i`` (0 where ``inv_v``/``inv_a`` are empty).
    The same floating-point operations as the numpy statements there, so the report is unchanged."""
    q_next, qd_next = integrate_step(q, qd, qdd, dt, q_min, q_max, limits)
    n = q.shape[0]
    speed = np.sqrt(np.dot(qd, qd))
    accel = 0.0
    speed_ratio = 0.0
    accel_ratio = 0.0
    for i in range(n):  # maxima as np.max takes them: a NaN anywhere makes the maximum NaN
        a = abs(qdd[i])
        if a > accel or a != a:
            accel = a if accel == accel else accel
        if inv_a.shape[0] == n:
            r = a * inv_a[i]
            if (r > accel_ratio or i == 0 or r != r) and accel_ratio == accel_ratio:
                accel_ratio = r
        if inv_v.shape[0] == n:
            r = abs(qd_next[i]) * inv_v[i]
            if (r > speed_ratio or i == 0 or r != r) and speed_ratio == speed_ratio:
                speed_ratio = r
    return q_next, qd_next, speed, accel, speed_ratio, accel_ratio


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
