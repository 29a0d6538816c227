"""Compiled (numba) barrier rows: the fast path of :meth:`app.control.barriers.CapsuleBarriers.rows`.

:func:`barrier_rows` computes, for the kept pairs of the risk space's pair table, what the numpy
method computes (the capsules in the world frame, the same compiled distance kernel
:func:`app.geometry._kernels.segment_distance_pair`, ``J_d = n̂ᵀ(J_p(x_b) - J_p(x_a))`` and
``n̂ᵀ v_obs``) in one call; checked against it in ``tests/test_cbf.py``. The numpy method is the
readable statement and the oracle; this exists because the CBF filter runs every tick.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from app.geometry._kernels import segment_distance_pair

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@njit(**_JIT)
def barrier_rows(R, p, cap_link, cap_a, cap_b, cap_r, obs_a, obs_b, obs_r, obs_va, obs_vb,
                 ia, ib, link_a, link_b, obs_idx, support, J_world):
    """``(d (P,), J_d (P, n), dd_obs (P,))`` for pairs ``ia[k], ib[k]`` (capsule indices: robot
    capsules first, then the obstacles), ``link_a/link_b`` their links (``n + 1``: a person's),
    ``obs_idx`` the obstacle of each pair (-1: a self pair), ``support`` (n + 2, n)."""
    C = cap_link.shape[0]
    n = J_world.shape[1]
    P = ia.shape[0]
    d = np.empty(P)
    Jd = np.zeros((P, n))
    dd = np.zeros(P)
    ends = np.empty((2, 3))
    pts = np.empty((2, 2, 3))
    rad = np.empty(2)
    for k in range(P):
        for side in range(2):
            c = ia[k] if side == 0 else ib[k]
            if c < C:
                L = cap_link[c]
                for e in range(2):
                    loc = cap_a[c] if e == 0 else cap_b[c]
                    for i in range(3):
                        ends[e, i] = R[L, i, 0] * loc[0] + R[L, i, 1] * loc[1] + R[L, i, 2] * loc[2] + p[L, i]
                rad[side] = cap_r[c]
            else:
                o = c - C
                for i in range(3):
                    ends[0, i] = obs_a[o, i]
                    ends[1, i] = obs_b[o, i]
                rad[side] = obs_r[o]
            for e in range(2):
                for i in range(3):
                    pts[side, e, i] = ends[e, i]
        dk, xax, xay, xaz, xbx, xby, xbz, nx, ny, nz, _, t, _ = segment_distance_pair(
            pts[0, 0, 0], pts[0, 0, 1], pts[0, 0, 2], pts[0, 1, 0], pts[0, 1, 1], pts[0, 1, 2],
            pts[1, 0, 0], pts[1, 0, 1], pts[1, 0, 2], pts[1, 1, 0], pts[1, 1, 1], pts[1, 1, 2], rad[0], rad[1])
        d[k] = dk
        # [n̂, x × n̂] J_world: n̂ᵀ J_p(x) on the links that carry x
        wa = (nx, ny, nz, xay * nz - xaz * ny, xaz * nx - xax * nz, xax * ny - xay * nx)
        wb = (nx, ny, nz, xby * nz - xbz * ny, xbz * nx - xbx * nz, xbx * ny - xby * nx)
        la, lb = link_a[k], link_b[k]
        for j in range(n):
            sa = 0.0
            sb = 0.0
            for i in range(6):
                sa += wa[i] * J_world[i, j]
                sb += wb[i] * J_world[i, j]
            Jd[k, j] = sb * support[lb, j] - sa * support[la, j]
        o = obs_idx[k]
        if o >= 0:
            vx = (1.0 - t) * obs_va[o, 0] + t * obs_vb[o, 0]
            vy = (1.0 - t) * obs_va[o, 1] + t * obs_vb[o, 1]
            vz = (1.0 - t) * obs_va[o, 2] + t * obs_vb[o, 2]
            dd[k] = nx * vx + ny * vy + nz * vz
    return d, Jd, dd
