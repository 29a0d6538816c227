"""Compiled fast path of :meth:`app.risk.space.RiskSpace.evaluate` (numba).

One fused kernel does, per tick: capsule end points in the world frame, every Cartesian pair's
distance (the scalar kernel of :mod:`app.geometry._kernels`), the active rows' J_r, J,
drift and w (eqs 5-11 and the moving-obstacle terms), the joint-limit rows and phi. The maths,
row order and conventions are those of the numpy implementation in ``space.py``, which stays
the oracle: ``tests/test_risk_kernel.py`` checks that both agree to round-off.

:func:`risk_kernel` allocates its outputs fresh (a handful of small arrays), so the RiskState
built from them never aliases another call's buffers, and returns a :class:`RiskRows`. The fused
tick (app.control._kernels) calls :func:`risk_rows_into` instead, which writes the same rows into
the tick's preallocated workspace and allocates nothing. Codes and constants (PHI_CODES, KIND_*)
are owned by the numpy modules and imported here.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from app.geometry._kernels import segment_distance_pair
from app.risk.shaping import PHI_CODES
from app.risk.space import KIND_JOINT_LOWER, KIND_JOINT_UPPER, KIND_OBSTACLE, KIND_SELF

_JIT = dict(cache=True, nogil=True, error_model="numpy")
_PHI_PAPER = PHI_CODES["paper"]


class RiskRows(NamedTuple):
    """What :func:`risk_kernel` returns, by name (the fields of RiskState, with ``m`` first)."""

    m: int
    pair: np.ndarray
    kind: np.ndarray
    r: np.ndarray
    r_plus: np.ndarray
    dphi: np.ndarray
    J_r: np.ndarray
    J: np.ndarray
    drift: np.ndarray
    w: np.ndarray
    r_plus_dot: np.ndarray
    x_robot_m: np.ndarray
    x_other_m: np.ndarray
    d_cart_m: np.ndarray
    d_joint_rad: np.ndarray
    min_obstacle_distance_m: float
    min_self_distance_m: float
    closest_grad_d: np.ndarray
    closest_distance_m: float


@njit(inline="always", **_JIT)
def _phi(r, code):
    """app.risk.shaping.phi for one r (PHI_CODES: paper r^3/3, else cubic r^3)."""
    r2 = r * r
    if code == _PHI_PAPER:
        return r2 * r / 3.0, r2, 2.0 * r
    return r2 * r, 3.0 * r2, 6.0 * r


@njit(**_JIT)
def risk_kernel(
    cap_link, cap_a, cap_b, cap_r,
    R_link, p_link,
    obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
    ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
    JW, V, A, support,
    q, qd, q_min, q_max,
    dbar_C, dbar_self, dbar_J, phi_code, use_env, min_centre_dist,
):
    """:class:`RiskRows` in fresh arrays (numba builds it; the fused tick writes the same rows into
    its preallocated workspace with :func:`risk_rows_into` instead)."""
    n = q.shape[0]
    P = ia.shape[0]
    M = P + 2 * n
    N = cap_link.shape[0] + obs_r.shape[0]
    P0, P1, Rad = np.empty((N, 3)), np.empty((N, 3)), np.empty(N)
    d_c, d_j = np.empty(P), np.empty(2 * n)
    pair, kind = np.empty(M, np.int64), np.empty(M, np.int64)
    r, r_plus, dphi, drift, w, rpd = np.empty(M), np.empty(M), np.empty(M), np.empty(M), np.empty(M), np.empty(M)
    J_r, J = np.empty((M, n)), np.empty((M, n))
    x_r, x_o = np.empty((M, 3)), np.empty((M, 3))
    grad = np.empty(n)
    m, min_obs, min_self, best_d = risk_rows_into(
        P0, P1, Rad, d_c, d_j, pair, kind, r, r_plus, dphi, J_r, J, drift, w, rpd, x_r, x_o, grad,
        cap_link, cap_a, cap_b, cap_r, R_link, p_link,
        obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
        ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
        JW, V, A, support, q, qd, q_min, q_max,
        dbar_C, dbar_self, dbar_J, phi_code, use_env, min_centre_dist,
    )
    return RiskRows(m, pair[:m], kind[:m], r[:m], r_plus[:m], dphi[:m], J_r[:m], J[:m], drift[:m], w[:m], rpd[:m],
                    x_r[:m], x_o[:m], d_c, d_j, min_obs, min_self, grad, best_d)


@njit(**_JIT)
def risk_rows_into(
    P0, P1, Rad, d_c, d_j, pair, kind, r, r_plus, dphi, J_r, J, drift, w, rpd, x_r, x_o, grad,
    cap_link, cap_a, cap_b, cap_r,
    R_link, p_link,
    obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
    ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
    JW, V, A, support,
    q, qd, q_min, q_max,
    dbar_C, dbar_self, dbar_J, phi_code, use_env, min_centre_dist,
):
    """The rows of :func:`risk_kernel` written into caller-owned arrays, allocating nothing:
    ``P0, P1`` (C+K, 3) and ``Rad`` (C+K,) scratch; ``d_c`` (P,), ``d_j`` (2n,), ``grad`` (n,);
    the per-row arrays sized for every pair active (M = P + 2n rows). Returns
    ``(m, min_obstacle_distance_m, min_self_distance_m, closest_distance_m)``; rows ``[:m]`` hold
    the active pairs."""
    C = cap_link.shape[0]
    K = obs_r.shape[0]
    L_robot = V.shape[0]  # links n+1 (index n+1 = obstacles: no motion from q)
    n = q.shape[0]
    P = ia.shape[0]
    # capsule end points, world frame (robot first, then obstacles)
    for c in range(C):
        L = cap_link[c]
        for i in range(3):
            P0[c, i] = R_link[L, i, 0] * cap_a[c, 0] + R_link[L, i, 1] * cap_a[c, 1] + R_link[L, i, 2] * cap_a[c, 2] + p_link[L, i]
            P1[c, i] = R_link[L, i, 0] * cap_b[c, 0] + R_link[L, i, 1] * cap_b[c, 1] + R_link[L, i, 2] * cap_b[c, 2] + p_link[L, i]
        Rad[c] = cap_r[c]
    for k in range(K):
        for i in range(3):
            P0[C + k, i] = obs_a[k, i]
            P1[C + k, i] = obs_b[k, i]
        Rad[C + k] = obs_r[k]

    for k in range(n):
        grad[k] = 0.0
    min_obs = np.inf
    min_self = np.inf
    best = -1
    best_d = np.inf
    bnx = bny = bnz = bxx = bxy = bxz = 0.0
    m = 0
    for p in range(P):
        a = ia[p]
        b = ib[p]
        d, xax, xay, xaz, xbx, xby, xbz, nx, ny, nz, s, t, cd = segment_distance_pair(
            P0[a, 0], P0[a, 1], P0[a, 2], P1[a, 0], P1[a, 1], P1[a, 2],
            P0[b, 0], P0[b, 1], P0[b, 2], P1[b, 0], P1[b, 1], P1[b, 2], Rad[a], Rad[b])
        d_c[p] = d
        is_obs = p < n_obs_pairs
        if is_obs:
            if d < min_obs:
                min_obs = d
            if movable[p] and d < best_d:  # closest pair on geometry that q moves (for the VL baseline)
                best_d = d
                best = p
                bnx, bny, bnz, bxx, bxy, bxz = nx, ny, nz, xax, xay, xaz
        elif d < min_self:
            min_self = d
        dbar = dbar_C if is_obs else dbar_self
        if d > dbar:
            continue
        la = link_a[p]
        lb = link_b[p]
        lb_robot = lb < L_robot
        # W = [n, x x n] for both witness points
        wa3 = xay * nz - xaz * ny
        wa4 = xaz * nx - xax * nz
        wa5 = xax * ny - xay * nx
        wb3 = xby * nz - xbz * ny
        wb4 = xbz * nx - xbx * nz
        wb5 = xbx * ny - xby * nx
        for k in range(n):
            ja = nx * JW[0, k] + ny * JW[1, k] + nz * JW[2, k] + wa3 * JW[3, k] + wa4 * JW[4, k] + wa5 * JW[5, k]
            jb = nx * JW[0, k] + ny * JW[1, k] + nz * JW[2, k] + wb3 * JW[3, k] + wb4 * JW[4, k] + wb5 * JW[5, k]
            sb = support[lb, k] if lb_robot else 0.0
            J_r[m, k] = -(jb * sb - ja * support[la, k]) / dbar
        # witness point velocities and drifts: v = V_lin + w x x ; a = A_lin + alpha x x + w x v
        vax = V[la, 0] + (V[la, 4] * xaz - V[la, 5] * xay)
        vay = V[la, 1] + (V[la, 5] * xax - V[la, 3] * xaz)
        vaz = V[la, 2] + (V[la, 3] * xay - V[la, 4] * xax)
        if lb_robot:
            vbx = V[lb, 0] + (V[lb, 4] * xbz - V[lb, 5] * xby)
            vby = V[lb, 1] + (V[lb, 5] * xbx - V[lb, 3] * xbz)
            vbz = V[lb, 2] + (V[lb, 3] * xby - V[lb, 4] * xbx)
        else:
            vbx = vby = vbz = 0.0
        aax = A[la, 0] + (A[la, 4] * xaz - A[la, 5] * xay) + (V[la, 4] * vaz - V[la, 5] * vay)
        aay = A[la, 1] + (A[la, 5] * xax - A[la, 3] * xaz) + (V[la, 5] * vax - V[la, 3] * vaz)
        aaz = A[la, 2] + (A[la, 3] * xay - A[la, 4] * xax) + (V[la, 3] * vay - V[la, 4] * vax)
        if lb_robot:
            abx = A[lb, 0] + (A[lb, 4] * xbz - A[lb, 5] * xby) + (V[lb, 4] * vbz - V[lb, 5] * vby)
            aby = A[lb, 1] + (A[lb, 5] * xbx - A[lb, 3] * xbz) + (V[lb, 5] * vbx - V[lb, 3] * vbz)
            abz = A[lb, 2] + (A[lb, 3] * xby - A[lb, 4] * xbx) + (V[lb, 3] * vby - V[lb, 4] * vbx)
        else:
            abx = aby = abz = 0.0
        ex = ey = ez = 0.0
        o = obs_idx[p]
        if use_env and o >= 0:
            u = 1.0 - t
            ex = u * obs_va[o, 0] + t * obs_vb[o, 0]
            ey = u * obs_va[o, 1] + t * obs_vb[o, 1]
            ez = u * obs_va[o, 2] + t * obs_vb[o, 2]
            abx += u * obs_aa[o, 0] + t * obs_ab[o, 0]
            aby += u * obs_aa[o, 1] + t * obs_ab[o, 1]
            abz += u * obs_aa[o, 2] + t * obs_ab[o, 2]
        rx = vbx - vax + ex
        ry = vby - vay + ey
        rz = vbz - vaz + ez
        dd = nx * rx + ny * ry + nz * rz
        px = rx - nx * dd
        py = ry - ny * dd
        pz = rz - nz * dd
        cdc = cd if cd > min_centre_dist else min_centre_dist
        ddd = nx * (abx - aax) + ny * (aby - aay) + nz * (abz - aaz) + (px * px + py * py + pz * pz) / cdc
        dd_env = nx * ex + ny * ey + nz * ez
        rr = (dbar - d) / dbar
        r_dot = -dd / dbar
        f, f1, f2 = _phi(rr, phi_code)
        pair[m] = p
        kind[m] = KIND_OBSTACLE if is_obs else KIND_SELF
        r[m] = rr
        r_plus[m] = f
        dphi[m] = f1
        for k in range(n):
            J[m, k] = f1 * J_r[m, k]
        drift[m] = f2 * r_dot * r_dot + f1 * (-ddd / dbar)
        w[m] = f1 * (-dd_env / dbar)
        rpd[m] = f1 * r_dot
        x_r[m, 0], x_r[m, 1], x_r[m, 2] = xax, xay, xaz
        x_o[m, 0], x_o[m, 1], x_o[m, 2] = xbx, xby, xbz
        m += 1
    # joint-limit rows (eq 9; Jdot_r = 0): lower sides first, then upper
    for j in range(2 * n):
        jj = j % n
        if j < n:
            d = q[jj] - q_min[jj]
            sgn = 1.0
        else:
            d = q_max[jj] - q[jj]
            sgn = -1.0
        d_j[j] = d
        if d > dbar_J:
            continue
        rr = (dbar_J - d) / dbar_J
        r_dot = -(sgn * qd[jj]) / dbar_J
        f, f1, f2 = _phi(rr, phi_code)
        pair[m] = P + j
        kind[m] = KIND_JOINT_LOWER if j < n else KIND_JOINT_UPPER
        r[m] = rr
        r_plus[m] = f
        dphi[m] = f1
        for k in range(n):
            J_r[m, k] = 0.0
            J[m, k] = 0.0
        for i in range(3):
            x_r[m, i] = np.nan
            x_o[m, i] = np.nan
        J_r[m, jj] = -sgn / dbar_J
        J[m, jj] = f1 * J_r[m, jj]
        drift[m] = f2 * r_dot * r_dot
        w[m] = 0.0
        rpd[m] = f1 * r_dot
        m += 1
    if best >= 0:
        la = link_a[best]
        w3 = bxy * bnz - bxz * bny
        w4 = bxz * bnx - bxx * bnz
        w5 = bxx * bny - bxy * bnx
        for k in range(n):
            grad[k] = -(bnx * JW[0, k] + bny * JW[1, k] + bnz * JW[2, k] + w3 * JW[3, k] + w4 * JW[4, k] + w5 * JW[5, k]) * support[la, k]
    return m, min_obs, min_self, best_d
