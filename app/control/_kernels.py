"""Compiled (numba) fast paths of the control law, the Cartesian task, the joint-limit box, SSM,
and the fused tick.

Each kernel computes exactly what its plain numpy counterpart computes and is checked against
it in ``tests/test_control.py`` and ``tests/test_limits_ssm.py``:

* :func:`vic_law` — :meth:`app.control.impedance.VirtualImpedance.compute` (eqs 19-22, 33 and
  the acceleration bound);
* :func:`cartesian_task` — :meth:`app.control.tasks.CartesianImpedance.terms`'s qdd_o;
* :func:`acceleration_box`, :func:`prioritised_saturation` — the same names in
  :mod:`app.control.limits` (joint limits as a box on qdd; the task cut before the avoidance);
* :func:`ssm_margin` — :func:`app.control.ssm.ssm_margin`;
* :func:`fused_vic_tick` — :class:`app.control.tick.ControlTick`'s composed path, in one call.

Constants and codes (SIGMA_FLOOR, ORIENTATION_FADE_R, PSI_CODES, BIND_*, the region indices) are
owned by the numpy modules and imported here. :func:`vic_law` returns a :class:`LawResult`. The
fused tick returns a plain tuple (numba boxes a NamedTuple at about twice a tuple's cost, and it
runs at 20 kHz) that :class:`FusedTick` names: ``FusedTick._make(fused_vic_tick(...))``.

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
from app.control.tasks import ORIENTATION_FADE_R, TASK_JOINT
from app.risk._kernels import risk_kernel
from app.risk.shaping import PSI_CODES
from app.robot._kernels import link_kernel, tool_kernel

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


class FusedTick(NamedTuple):
    """What :func:`fused_vic_tick` returns, by name (the first seven fields are LawResult's)."""

    qdd: np.ndarray
    sigma: np.ndarray
    psi: np.ndarray
    b_f: float
    saturated: bool
    region: int  # index into REGIONS
    satinfo: np.ndarray
    risk: tuple  # app.risk._kernels.RiskRows, as a plain tuple
    tool: tuple  # app.robot._kernels.tool_kernel: app.robot.model.ToolState's fields
    qdd_o: np.ndarray  # the task's command
    xd: np.ndarray  # tool point velocity
    ssm: tuple  # app.control.ssm.SSMState's fields (margin, scale, pair)


@njit(**_JIT)
def _bound(qdd, a_max, use_amax):
    if not use_amax:
        return qdd, False
    worst = 0.0
    for i in range(qdd.shape[0]):
        v = abs(qdd[i]) / a_max[i]
        if v > worst:
            worst = v
    if worst <= 1.0:
        return qdd, False
    return qdd / worst, True


@njit(**_JIT)
def acceleration_box(q, qd, dt, q_min, q_max, v_max, a_max):
    """``(lo, hi, bind_lo, bind_hi)`` of :func:`app.control.limits.acceleration_box`."""
    n = q.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    blo = np.empty(n, np.int64)
    bhi = np.empty(n, np.int64)
    for i in range(n):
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
    return lo, hi, blo, bhi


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
    inside = True
    for i in range(n):
        tol = 1e-12 * (1.0 + abs(lo[i]) + abs(hi[i]))
        if qdd_a[i] < lo[i] - tol or qdd_a[i] > hi[i] + tol:
            inside = False
    out = np.empty(n)
    info = np.array([1.0, 1.0, -1.0, 0.0])
    if inside:
        base = np.empty(n)
        for i in range(n):
            base[i] = _clip(qdd_a[i], lo[i], hi[i])
        s, j = _largest_scale(base, qdd_t, lo, hi)
        for i in range(n):
            out[i] = _clip(base[i] + s * qdd_t[i], lo[i], hi[i])
        if j >= 0:
            info[0] = s
            info[2] = j
            info[3] = bhi[j] if qdd_t[j] > 0 else blo[j]
        return out, info
    c = np.empty(n)
    d = np.empty(n)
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
    return out, info


_NO_SAT = np.array([1.0, 1.0, -1.0, 0.0])


@njit(**_JIT)
def vic_law(J, r_plus, drift, w, qd, qdd_o, k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax,
            lo, hi, blo, bhi, use_box):
    """Eq (22) with Psi from (21), the continuous (33) and the output bound: with ``use_box`` the
    prioritised saturation of ``P̄ q̈_r`` (kept) and ``N̄ q̈_o`` (cut first) into the joint-limit box
    ``[lo, hi]``; otherwise, with ``use_amax``, the uniform acceleration bound (the paper's sims).

    Returns a :class:`LawResult` (``region``: the index into app.control.regions.REGIONS, eq 25)."""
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
    if m == 0:
        if use_box:
            out, info = prioritised_saturation(np.zeros(n), qdd_o, lo, hi, blo, bhi)
            return LawResult(out, np.zeros(0), np.zeros(0), b_f, info[0] < 1.0 or info[1] < 1.0, _R_O, info)
        out, sat = _bound(qdd_o.copy(), a_max, use_amax)
        return LawResult(out, np.zeros(0), np.zeros(0), b_f, sat, _R_O, _NO_SAT.copy())
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    tol = max(m, n) * _EPS * s[0]
    if tol < SIGMA_FLOOR:
        tol = SIGMA_FLOOR
    k = 0
    for i in range(s.shape[0]):
        if s[i] > tol:
            k += 1
    sigma = s[:k].copy()
    psi = np.empty(k)
    for i in range(k):
        x = sigma[i] / sigma_thre
        if x > 1.0:
            x = 1.0
        psi[i] = x if psi_code == _PSI_LINEAR else x * x * (3.0 - 2.0 * x)
    # rhs = k_r r_+ + c, c = drift + b_r w
    # P̄ q̈_r = -V[(Ψ/σ)Uᵀ(k_r r_+ + c) + Ψ Vᵀ(b_r q̇)] (avoidance), N̄ q̈_o = q̈_o - VΨVᵀq̈_o (task)
    coef_a = np.empty(k)
    coef_t = np.empty(k)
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
    qdd_a = np.empty(n)
    qdd_t = qdd_o.copy()
    for j in range(n):
        acc_a = 0.0
        acc_t = 0.0
        for i in range(k):
            acc_a += Vt[i, j] * coef_a[i]
            acc_t += Vt[i, j] * coef_t[i]
        qdd_a[j] = -acc_a
        qdd_t[j] -= acc_t
    if use_box:
        qdd, info = prioritised_saturation(qdd_a, qdd_t, lo, hi, blo, bhi)
        sat = info[0] < 1.0 or info[1] < 1.0
    else:
        qdd, sat = _bound(qdd_a + qdd_t, a_max, use_amax)
        info = _NO_SAT.copy()
    below = 0
    for i in range(k):
        if psi[i] < 1.0:
            below += 1
    region = _R_O if k == 0 else (_R_P if below == 0 else (_R_BO if below == k else _R_BP))
    return LawResult(qdd, sigma, psi, b_f, sat, region, info)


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
    """qdd_o of the Cartesian impedance task (see app.control.tasks.CartesianImpedance); the
    orientation rows weighted by ``beta`` (1 far from risk, 0 at full risk), the null space under
    ``-B_null qd - K_null q_err`` (q_err = q - q_posture)."""
    n = qd.shape[0]
    Jv = Jx6[:3]
    xd = Jv @ qd
    acc = xdd_ref - K_x * (x - x_ref) - B_x * (xd - xd_ref) - a_drift
    Jt = np.empty((6, n))
    rhs = np.empty(6)
    for i in range(3):
        rhs[i] = acc[i]
        rhs[3 + i] = beta * (-B_w * omega[i] - alpha_drift[i])
        for k in range(n):
            Jt[i, k] = Jx6[i, k]
            Jt[3 + i, k] = beta * Jx6[3 + i, k]
    G = Jt @ Jt.T
    for i in range(6):
        G[i, i] += lam * lam
    Jinv = Jt.T @ np.linalg.solve(G, np.eye(6))
    N = np.eye(n) - Jinv @ Jt
    return Jinv @ rhs + N @ (-B_null * qd - K_null * q_err), xd


@njit(**_JIT)
def ssm_margin(R, p, V, cap_link, cap_a, cap_b, obs_va, obs_vb, d_c, ia, obs_idx, n_obs_pairs, qd, a_max,
               T_r, uncertainty, band, iso_speed):
    """``(margin, scale, pair)`` of :func:`app.control.ssm.ssm_margin` (ISO/TS 15066 eq 1 per
    bone x link pair; ``iso_speed > 0``: that constant human speed instead of the measured one)."""
    if n_obs_pairs == 0:
        return np.inf, 1.0, -1
    C = cap_link.shape[0]
    v_r = np.empty(C)
    for c in range(C):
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


@njit(**_JIT)
def fused_vic_tick(
    H, J_in, dJ_in, q, qd,
    p_tool, R_tool,
    cap_link, cap_a, cap_b, cap_r, support,
    obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
    ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
    q_min, q_max, dbar_C, dbar_self, dbar_J, phi_code, use_env, min_cd,
    task_code, gains, q_ref, x_ref, xd_ref, xdd_ref,
    k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax,
    box_q_min, box_q_max, box_v_max, box_a_max, use_box,
    use_ssm, ssm_T_r, ssm_unc, ssm_band, ssm_iso_speed,
):
    """One VIC tick in one call: link twists and tool state (app.robot._kernels), the risk space
    (app.risk._kernels), the task's qdd_o, the joint-limit box, the law and SSM. Returns the
    fields of :class:`FusedTick`. Nothing here re-states the maths."""
    n = q.shape[0]
    R, p, J, dJ, V, A = link_kernel(H, J_in, dJ_in, qd)
    risk = risk_kernel(
        cap_link, cap_a, cap_b, cap_r, R, p,
        obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
        ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
        J, V, A, support, q, qd, q_min, q_max,
        dbar_C, dbar_self, dbar_J, phi_code, use_env, min_cd,
    )
    tool = tool_kernel(R[n], p[n], p_tool, R_tool, J, V[n], A[n])
    x, _, Jx, _, omega, a_drift, alpha_drift = tool
    if task_code == TASK_JOINT:
        qdd_o = -gains[0] * (q - q_ref) - gains[1] * qd
        xd = Jx[:3] @ qd
    else:
        qdd_o, xd = cartesian_task(
            Jx, x, xd_ref, xdd_ref, x_ref, a_drift, omega, alpha_drift, qd,
            gains[0], gains[1], gains[2], gains[3], gains[4], gains[5] * orientation_weight(risk.r, risk.J_r),
            q - q_ref, gains[6],
        )
    if use_box:
        lo, hi, blo, bhi = acceleration_box(q, qd, dt, box_q_min, box_q_max, box_v_max, box_a_max)
    else:
        lo = hi = np.zeros(0)
        blo = bhi = np.zeros(0, np.int64)
    law = vic_law(
        risk.J, risk.r_plus, risk.drift, risk.w, qd, qdd_o,
        k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax, lo, hi, blo, bhi, use_box,
    )
    if use_ssm:
        ssm = ssm_margin(R, p, V, cap_link, cap_a, cap_b, obs_va, obs_vb, risk.d_cart_m, ia, obs_idx, n_obs_pairs,
                         qd, box_a_max, ssm_T_r, ssm_unc, ssm_band, ssm_iso_speed)
    else:
        ssm = (np.inf, 1.0, -1)
    return law[0:] + (risk[0:], tool, qdd_o, xd, ssm)
