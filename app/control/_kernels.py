"""Compiled (numba) fast paths of the control law, the Cartesian task, the joint-limit box and SSM.

Each kernel computes exactly what its plain numpy counterpart computes and is checked against
it in ``tests/test_control.py`` and ``tests/test_limits_ssm.py``:

* :func:`vic_law` — :meth:`app.control.impedance.VirtualImpedance.compute` (eqs 19-22, 33 and
  the acceleration bound);
* :func:`cartesian_task` — :meth:`app.control.tasks.CartesianImpedance.terms`'s qdd_o;
* :func:`acceleration_box`, :func:`prioritised_saturation` — the same names in
  :mod:`app.control.limits` (joint limits as a box on qdd; the task cut before the avoidance);
* :func:`ssm_margin` — :func:`app.control.ssm.ssm_margin`;

Constants and codes (SIGMA_FLOOR, ORIENTATION_FADE_R, PSI_CODES, BIND_*, the region indices) are
owned by the numpy modules and imported here. :func:`vic_law` returns a :class:`LawResult`. Each
building block has an ``*_into`` form writing into caller-owned arrays, allocating nothing: the
fused tick (:mod:`app.control.fused._kernels`) runs on those.

The numpy versions are the readable statement of the maths (and the oracle); these exist only
because the paper's loop runs at 20 kHz and numpy's per-call overhead alone exceeds 50 us.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from app.control.impedance import SIGMA_FLOOR
from app.control.limits import BIND_ACCEL, BIND_POSITION, BIND_SPEED
from app.control.regions import REGION_INDEX, S_BO, S_BP, S_O, S_P
from app.control.tasks import ORIENTATION_FADE_R
from app.risk.shaping import PSI_CODES

_JIT = dict(cache=True, nogil=True, error_model="numpy")
_EPS = float(np.finfo(float).eps)
_PSI_LINEAR = PSI_CODES["linear"]
_R_O, _R_BO, _R_BP, _R_P = REGION_INDEX[S_O], REGION_INDEX[S_BO], REGION_INDEX[S_BP], REGION_INDEX[S_P]


class LawResult(NamedTuple):
    """What :func:`vic_law` returns, by name."""

    qdd: np.ndarray  # the command
    sigma: np.ndarray  # (k,) non-zero singular values of J
    psi: np.ndarray  # (k,) diagonal of Psi
    b_f: float  # eq 33 factor
    saturated: bool
    region: int  # index into app.control.regions.REGIONS
    satinfo: np.ndarray  # (task scale, avoidance scale, joint, bound code): app.control.impedance.saturation_of


@njit(**_JIT)
def _bound_into(qdd, a_max, use_amax):
    """The uniform acceleration bound (the paper's simulations), in place; True when it cut."""
    if not use_amax:
        return False
    worst = 0.0
    for i in range(qdd.shape[0]):
        v = abs(qdd[i]) / a_max[i]
        if v > worst:
            worst = v
    if worst <= 1.0:
        return False
    for i in range(qdd.shape[0]):
        qdd[i] /= worst
    return True


@njit(**_JIT)
def acceleration_box(q, qd, dt, q_min, q_max, v_max, a_max):
    """``(lo, hi, bind_lo, bind_hi)`` of :func:`app.control.limits.acceleration_box`."""
    n = q.shape[0]
    lo, hi, blo, bhi = np.empty(n), np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64)
    acceleration_box_into(lo, hi, blo, bhi, q, qd, dt, q_min, q_max, v_max, a_max)
    return lo, hi, blo, bhi


@njit(**_JIT)
def acceleration_box_into(lo, hi, blo, bhi, q, qd, dt, q_min, q_max, v_max, a_max):
    """:func:`acceleration_box` written into caller-owned (n,) arrays."""
    for i in range(q.shape[0]):
        A = a_max[i]
        V = v_max[i]
        room_hi = q_max[i] - q[i]
        if room_hi < 0.0:
            room_hi = 0.0
        room_lo = q[i] - q_min[i]
        if room_lo < 0.0:
            room_lo = 0.0
        h, bh = A, BIND_ACCEL
        c = (V - qd[i]) / dt
        if c < h:
            h, bh = c, BIND_SPEED
        c = 2.0 * (room_hi - qd[i] * dt) / (dt * dt)
        if c < h:
            h, bh = c, BIND_POSITION
        hh = 0.5 * A * dt
        x = room_hi - 0.5 * dt * qd[i]
        c = (-hh + np.sqrt(hh * hh + 2.0 * A * (x if x > 0.0 else 0.0)) - qd[i]) / dt
        if c < h:
            h, bh = c, BIND_POSITION
        l, bl = -A, BIND_ACCEL
        c = (-V - qd[i]) / dt
        if c > l:
            l, bl = c, BIND_SPEED
        c = 2.0 * (-room_lo - qd[i] * dt) / (dt * dt)
        if c > l:
            l, bl = c, BIND_POSITION
        x = room_lo + 0.5 * dt * qd[i]
        c = (hh - np.sqrt(hh * hh + 2.0 * A * (x if x > 0.0 else 0.0)) - qd[i]) / dt
        if c > l:
            l, bl = c, BIND_POSITION
        if l > h:
            b = -qd[i] / dt
            if b > A:
                b = A
            elif b < -A:
                b = -A
            l = b
            h = b
        lo[i], hi[i], blo[i], bhi[i] = l, h, bl, bh


@njit(inline="always", **_JIT)
def _largest_scale(base, step, lo, hi):
    s = 1.0
    j = -1
    for i in range(base.shape[0]):
        if step[i] > 0.0:
            si = (hi[i] - base[i]) / step[i]
        elif step[i] < 0.0:
            si = (lo[i] - base[i]) / step[i]
        else:
            continue
        if si < s:
            s = si if si > 0.0 else 0.0
            j = i
    return s, j


@njit(inline="always", **_JIT)
def _clip(x, lo, hi):
    return lo if x < lo else (hi if x > hi else x)


@njit(**_JIT)
def prioritised_saturation(qdd_a, qdd_t, lo, hi, blo, bhi):
    """``(qdd, (task scale, avoidance scale, joint, bound code))`` of
    :func:`app.control.limits.prioritised_saturation`."""
    n = qdd_a.shape[0]
    out, info = np.empty(n), np.empty(4)
    prioritised_saturation_into(out, info, np.empty(n), np.empty(n), qdd_a, qdd_t, lo, hi, blo, bhi)
    return out, info


@njit(**_JIT)
def prioritised_saturation_into(out, info, base, d, qdd_a, qdd_t, lo, hi, blo, bhi):
    """:func:`prioritised_saturation` written into ``out`` (n,) and ``info`` (4,); ``base`` and
    ``d`` are (n,) scratch."""
    n = qdd_a.shape[0]
    inside = True
    for i in range(n):
        tol = 1e-12 * (1.0 + abs(lo[i]) + abs(hi[i]))
        if qdd_a[i] < lo[i] - tol or qdd_a[i] > hi[i] + tol:
            inside = False
    info[0], info[1], info[2], info[3] = 1.0, 1.0, -1.0, 0.0
    if inside:
        for i in range(n):
            base[i] = _clip(qdd_a[i], lo[i], hi[i])
        s, j = _largest_scale(base, qdd_t, lo, hi)
        for i in range(n):
            out[i] = _clip(base[i] + s * qdd_t[i], lo[i], hi[i])
        if j >= 0:
            info[0] = s
            info[2] = j
            info[3] = bhi[j] if qdd_t[j] > 0 else blo[j]
        return
    c = base
    for i in range(n):
        c[i] = _clip(0.0, lo[i], hi[i])
        d[i] = qdd_a[i] - c[i]
    t, j = _largest_scale(c, d, lo, hi)
    for i in range(n):
        out[i] = _clip(c[i] + t * d[i], lo[i], hi[i])
    info[0] = 0.0
    info[1] = t
    if j >= 0:
        info[2] = j
        info[3] = bhi[j] if d[j] > 0 else blo[j]


@njit(**_JIT)
def vic_law(J, r_plus, drift, w, qd, qdd_o, k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax,
            lo, hi, blo, bhi, use_box):
    """Eq (22) with Psi from (21), the continuous (33) and the output bound: with ``use_box`` the
    prioritised saturation of ``P̄ q̈_r`` (kept) and ``N̄ q̈_o`` (cut first) into the joint-limit box
    ``[lo, hi]``; otherwise, with ``use_amax``, the uniform acceleration bound (the paper's sims).

    Returns a :class:`LawResult` (``region``: the index into app.control.regions.REGIONS, eq 25)."""
    n = qd.shape[0]
    qdd, sigma, psi, info = np.empty(n), np.empty(n), np.empty(n), np.empty(4)
    k, b_f, sat, region = vic_law_into(
        qdd, sigma, psi, info, np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n),
        J, r_plus, drift, w, qd, qdd_o, k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax,
        lo, hi, blo, bhi, use_box)
    return LawResult(qdd, sigma[:k].copy(), psi[:k].copy(), b_f, sat, region, info)


@njit(**_JIT)
def vic_law_into(qdd, sigma, psi, info, coef_a, coef_t, qdd_a, qdd_t, s1, s2,
                 J, r_plus, drift, w, qd, qdd_o, k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax,
                 lo, hi, blo, bhi, use_box):
    """:func:`vic_law` written into caller-owned arrays: ``qdd`` (n,), ``sigma[:k]`` and
    ``psi[:k]`` (n,), ``info`` (4,); ``coef_a, coef_t, qdd_a, qdd_t, s1, s2`` (n,) scratch.
    Returns ``(k, b_f, saturated, region)``. Only the SVD allocates (LAPACK's workspace)."""
    n = qd.shape[0]
    m = J.shape[0]
    b_f = 0.0
    for i in range(n):
        b_f += qd[i] * qd[i]
    b_f = b_f / (qd_thre * qd_thre)
    if b_f < 1.0:
        b_f = 1.0
    cap = 1.0 / (b_r * dt)
    if cap < 1.0:
        cap = 1.0
    if b_f > cap:
        b_f = cap
    br = b_f * b_r
    k = 0
    if m == 0:
        for i in range(n):
            qdd_a[i] = 0.0
            qdd_t[i] = qdd_o[i]
    else:
        U, s, Vt = np.linalg.svd(J, full_matrices=False)
        tol = max(m, n) * _EPS * s[0]
        if tol < SIGMA_FLOOR:
            tol = SIGMA_FLOOR
        for i in range(s.shape[0]):
            if s[i] > tol:
                sigma[k] = s[i]
                k += 1
        for i in range(k):
            x = sigma[i] / sigma_thre
            if x > 1.0:
                x = 1.0
            psi[i] = x if psi_code == _PSI_LINEAR else x * x * (3.0 - 2.0 * x)
        # rhs = k_r r_+ + c, c = drift + b_r w
        # P̄ q̈_r = -V[(Ψ/σ)Uᵀ(k_r r_+ + c) + Ψ Vᵀ(b_r q̇)] (avoidance), N̄ q̈_o = q̈_o - VΨVᵀq̈_o (task)
        for i in range(k):
            ut = 0.0
            for j in range(m):
                ut += U[j, i] * (k_r * r_plus[j] + (drift[j] + br * w[j]))
            va = 0.0
            vo = 0.0
            for j in range(n):
                va += Vt[i, j] * (br * qd[j])
                vo += Vt[i, j] * qdd_o[j]
            coef_a[i] = (psi[i] / sigma[i]) * ut + psi[i] * va
            coef_t[i] = psi[i] * vo
        for j in range(n):
            acc_a = 0.0
            acc_t = 0.0
            for i in range(k):
                acc_a += Vt[i, j] * coef_a[i]
                acc_t += Vt[i, j] * coef_t[i]
            qdd_a[j] = -acc_a
            qdd_t[j] = qdd_o[j] - acc_t
    if use_box:
        prioritised_saturation_into(qdd, info, s1, s2, qdd_a, qdd_t, lo, hi, blo, bhi)
        sat = info[0] < 1.0 or info[1] < 1.0
    else:
        for i in range(n):
            qdd[i] = qdd_a[i] + qdd_t[i]
        sat = _bound_into(qdd, a_max, use_amax)
        info[0], info[1], info[2], info[3] = 1.0, 1.0, -1.0, 0.0
    below = 0
    for i in range(k):
        if psi[i] < 1.0:
            below += 1
    region = _R_O if k == 0 else (_R_P if below == 0 else (_R_BO if below == k else _R_BP))
    return k, b_f, sat, region


@njit(**_JIT)
def orientation_weight(r, J_r):
    """:func:`app.control.tasks.orientation_weight`: ``1 - clip(max r_i, 0, 1)`` over the active
    rows whose J_r row is not zero."""
    worst = 0.0
    for i in range(r.shape[0]):
        nz = False
        for k in range(J_r.shape[1]):
            if J_r[i, k] != 0.0:
                nz = True
                break
        if nz and r[i] > worst:
            worst = r[i]
    worst = worst / ORIENTATION_FADE_R
    return 1.0 - (worst if worst < 1.0 else 1.0)


@njit(**_JIT)
def cartesian_task(Jx6, x, xd_ref, xdd_ref, x_ref, a_drift, omega, alpha_drift, qd, K_x, B_x, B_w, B_null, lam, beta,
                   q_err, K_null):
    """``(qdd_o, xd)`` of the Cartesian impedance task (see app.control.tasks.CartesianImpedance);
    the orientation rows weighted by ``beta`` (1 far from risk, 0 at full risk), the null space under
    ``-B_null qd - K_null q_err`` (q_err = q - q_posture)."""
    n = qd.shape[0]
    qdd_o, xd = np.empty(n), np.empty(3)
    cartesian_task_into(qdd_o, xd, np.empty((6, n)), np.empty((6, 6)), np.empty(6),
                        Jx6, x, xd_ref, xdd_ref, x_ref, a_drift, omega, alpha_drift, qd, K_x, B_x, B_w, B_null, lam, beta,
                        q_err, np.zeros(n), K_null)
    return qdd_o, xd


@njit(**_JIT)
def cartesian_task_into(qdd_o, xd, Jt, G, y, Jx6, x, xd_ref, xdd_ref, x_ref, a_drift, omega, alpha_drift, qd,
                        K_x, B_x, B_w, B_null, lam, beta, q, q_posture, K_null):
    """:func:`cartesian_task` into ``qdd_o`` (n,) and ``xd`` (3,); ``Jt`` (6, n), ``G`` (6, 6) and
    ``y`` (6,) scratch. With the DLS inverse ``J⁺ = Jtᵀ G⁻¹``, ``G = Jt Jtᵀ + λ² I`` and the
    null-space term ``z = -B_null q̇ - K_null (q - q_posture)``:
    ``J⁺ rhs + (I - J⁺ Jt) z = Jtᵀ G⁻¹ (rhs - Jt z) + z`` — one 6 x 6 Cholesky solve (G is SPD
    for λ > 0), no inverse and no n x n projector."""
    n = qd.shape[0]
    for i in range(3):
        v = 0.0
        for k in range(n):
            v += Jx6[i, k] * qd[k]
        xd[i] = v
    for i in range(3):
        y[i] = xdd_ref[i] - K_x * (x[i] - x_ref[i]) - B_x * (xd[i] - xd_ref[i]) - a_drift[i]
        y[3 + i] = beta * (-B_w * omega[i] - alpha_drift[i])
        for k in range(n):
            Jt[i, k] = Jx6[i, k]
            Jt[3 + i, k] = beta * Jx6[3 + i, k]
    for i in range(6):
        v = 0.0
        for k in range(n):
            v += Jt[i, k] * (B_null * qd[k] + K_null * (q[k] - q_posture[k]))
        y[i] += v  # rhs - Jt z
        for j in range(i + 1):
            g = 0.0
            for k in range(n):
                g += Jt[i, k] * Jt[j, k]
            G[i, j] = g
        G[i, i] += lam * lam
    for j in range(6):  # G = L Lᵀ, L in G's lower triangle
        v = G[j, j]
        for k in range(j):
            v -= G[j, k] * G[j, k]
        G[j, j] = np.sqrt(v)
        for i in range(j + 1, 6):
            v = G[i, j]
            for k in range(j):
                v -= G[i, k] * G[j, k]
            G[i, j] = v / G[j, j]
    for i in range(6):  # L u = y
        v = y[i]
        for k in range(i):
            v -= G[i, k] * y[k]
        y[i] = v / G[i, i]
    for i in range(5, -1, -1):  # Lᵀ z = u
        v = y[i]
        for k in range(i + 1, 6):
            v -= G[k, i] * y[k]
        y[i] = v / G[i, i]
    for k in range(n):
        v = 0.0
        for i in range(6):
            v += Jt[i, k] * y[i]
        qdd_o[k] = v - B_null * qd[k] - K_null * (q[k] - q_posture[k])


@njit(**_JIT)
def ssm_margin(R, p, V, cap_link, cap_a, cap_b, obs_va, obs_vb, d_c, ia, obs_idx, n_obs_pairs, qd, a_max,
               T_r, uncertainty, band, iso_speed):
    """``(margin, scale, pair)`` of :func:`app.control.ssm.ssm_margin` (ISO/TS 15066 eq 1 per
    bone x link pair; ``iso_speed > 0``: that constant human speed instead of the measured one)."""
    return ssm_margin_into(np.empty(cap_link.shape[0]), R, p, V, cap_link, cap_a, cap_b, obs_va, obs_vb, d_c, ia,
                           obs_idx, n_obs_pairs, qd, a_max, T_r, uncertainty, band, iso_speed)


@njit(**_JIT)
def ssm_margin_into(v_r, R, p, V, cap_link, cap_a, cap_b, obs_va, obs_vb, d_c, ia, obs_idx, n_obs_pairs, qd, a_max,
                    T_r, uncertainty, band, iso_speed):
    """:func:`ssm_margin` with the per-capsule speeds in ``v_r`` (C,) scratch."""
    if n_obs_pairs == 0:
        return np.inf, 1.0, -1
    for c in range(cap_link.shape[0]):
        L = cap_link[c]
        best = 0.0
        for e in range(2):
            loc = cap_a[c] if e == 0 else cap_b[c]
            x0 = R[L, 0, 0] * loc[0] + R[L, 0, 1] * loc[1] + R[L, 0, 2] * loc[2] + p[L, 0]
            x1 = R[L, 1, 0] * loc[0] + R[L, 1, 1] * loc[1] + R[L, 1, 2] * loc[2] + p[L, 1]
            x2 = R[L, 2, 0] * loc[0] + R[L, 2, 1] * loc[1] + R[L, 2, 2] * loc[2] + p[L, 2]
            v0 = V[L, 0] + (V[L, 4] * x2 - V[L, 5] * x1)
            v1 = V[L, 1] + (V[L, 5] * x0 - V[L, 3] * x2)
            v2 = V[L, 2] + (V[L, 3] * x1 - V[L, 4] * x0)
            s = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            if s > best:
                best = s
        v_r[c] = best
    T_s = 0.0
    for i in range(qd.shape[0]):
        t = abs(qd[i]) / a_max[i]
        if t > T_s:
            T_s = t
    margin = np.inf
    arg = -1
    for k in range(n_obs_pairs):
        o = obs_idx[k]
        if iso_speed > 0.0:
            vh = iso_speed
        else:
            sa = np.sqrt(obs_va[o, 0] ** 2 + obs_va[o, 1] ** 2 + obs_va[o, 2] ** 2)
            sb = np.sqrt(obs_vb[o, 0] ** 2 + obs_vb[o, 1] ** 2 + obs_vb[o, 2] ** 2)
            vh = sa if sa > sb else sb
        vr = v_r[ia[k]]
        mg = d_c[k] - (vh * (T_r + T_s) + vr * T_r + 0.5 * vr * T_s + uncertainty)
        if mg < margin:
            margin = mg
            arg = k
    scale = margin / band
    if scale < 0.0:
        scale = 0.0
    elif scale > 1.0:
        scale = 1.0
    return margin, scale, arg
