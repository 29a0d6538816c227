"""The fused tick: :class:`app.control.tick.ControlTick`'s composed path (link twists and tool
state, the risk space, the task, the joint-limit box, the law (22) and SSM) in one compiled call,
and the workspace it writes into.

The tick runs on the ``*_into`` building blocks of :mod:`app.control._kernels` and
:mod:`app.risk._kernels` inside a :class:`FusedWorkspace` allocated once per pair-table size, and
returns scalars only (:class:`FusedTick`): boxing the ~30 arrays the tick used to return cost
about as much as its maths (measured: 31 -> 19 us per call). It is checked against the composed
numpy tick in ``tests/test_control.py`` and ``tests/test_limits_ssm.py``, and its workspace in
``tests/test_kernels_workspace.py``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from app.control._kernels import (
    _JIT, _R_O, acceleration_box_into, cartesian_task_into, orientation_weight, ssm_margin_into, vic_law_into,
)
from app.control.tasks import TASK_JOINT
from app.risk._kernels import risk_rows_into
from app.robot._kernels import link_kernel, tool_kernel


class FusedTick(NamedTuple):
    """What :func:`fused_vic_tick` returns, by name: scalars only (the arrays are in its
    :class:`FusedWorkspace`)."""

    m: int  # active risk rows
    k: int  # non-zero singular values of J
    b_f: float  # eq 33 factor
    saturated: bool
    region: int  # index into REGIONS
    min_obstacle_distance_m: float
    min_self_distance_m: float
    closest_distance_m: float
    r_plus_norm: float
    tracking_error_m: float  # 0 without a Cartesian reference
    ssm_margin_m: float  # app.control.ssm.SSMState's fields (margin, scale, pair)
    ssm_scale: float
    ssm_pair: int
    fault: int  # FAULT_NONE, FAULT_STATE (q or qd not finite: nothing computed), FAULT_COMMAND (qdd not finite)


FAULT_NONE, FAULT_STATE, FAULT_COMMAND = 0, 1, 2


# ------------------------------------------------------------------ the fused tick and its workspace
def workspace_fields(n: int, C: int, K: int, P: int) -> tuple[tuple, tuple]:
    """The fused tick's workspace, in order: ``(name, shape)`` of the float64 views, then of the
    int64 views, for n joints, C robot capsules, K obstacle capsules, P Cartesian pairs (M = P + 2n
    rows: every pair and joint side active). :func:`_carve` cuts the same views in compiled code."""
    N, M = C + K, P + 2 * n
    floats = (
        ("P0", (N, 3)), ("P1", (N, 3)), ("Rad", (N,)), ("d_cart_m", (P,)), ("d_joint_rad", (2 * n,)),
        ("r", (M,)), ("r_plus", (M,)), ("dphi", (M,)), ("J_r", (M, n)), ("J", (M, n)), ("drift", (M,)), ("w", (M,)),
        ("r_plus_dot", (M,)), ("x_robot_m", (M, 3)), ("x_other_m", (M, 3)), ("closest_grad_d", (n,)),
        ("qdd", (n,)), ("sigma", (n,)), ("psi", (n,)), ("satinfo", (4,)), ("coef_a", (n,)), ("coef_t", (n,)),
        ("qdd_a", (n,)), ("qdd_t", (n,)), ("s1", (n,)), ("s2", (n,)), ("lo", (n,)), ("hi", (n,)),
        ("qdd_o", (n,)), ("xd", (3,)), ("Jt", (6, n)), ("G", (6, 6)), ("y", (6,)),
        ("tool_x", (3,)), ("tool_R", (3, 3)), ("tool_J", (6, n)), ("tool_v", (3,)), ("tool_w", (3,)),
        ("tool_a", (3,)), ("tool_al", (3,)), ("v_r", (C,)),
    )
    ints = (("pair", (M,)), ("kind", (M,)), ("blo", (n,)), ("bhi", (n,)))
    return floats, ints


@njit(inline="always", **_JIT)
def _take(buf, o, size):
    return buf[o:o + size], o + size


@njit(**_JIT)
def _carve(wf, wi, n, C, K, P):
    """The views of :func:`workspace_fields` (same order), and the two end offsets."""
    N, M = C + K, P + 2 * n
    P0, o = _take(wf, 0, 3 * N)
    P1, o = _take(wf, o, 3 * N)
    Rad, o = _take(wf, o, N)
    d_c, o = _take(wf, o, P)
    d_j, o = _take(wf, o, 2 * n)
    r, o = _take(wf, o, M)
    r_plus, o = _take(wf, o, M)
    dphi, o = _take(wf, o, M)
    J_r, o = _take(wf, o, M * n)
    J, o = _take(wf, o, M * n)
    drift, o = _take(wf, o, M)
    w, o = _take(wf, o, M)
    rpd, o = _take(wf, o, M)
    x_r, o = _take(wf, o, 3 * M)
    x_o, o = _take(wf, o, 3 * M)
    grad, o = _take(wf, o, n)
    qdd, o = _take(wf, o, n)
    sigma, o = _take(wf, o, n)
    psi, o = _take(wf, o, n)
    info, o = _take(wf, o, 4)
    coef_a, o = _take(wf, o, n)
    coef_t, o = _take(wf, o, n)
    qdd_a, o = _take(wf, o, n)
    qdd_t, o = _take(wf, o, n)
    s1, o = _take(wf, o, n)
    s2, o = _take(wf, o, n)
    lo, o = _take(wf, o, n)
    hi, o = _take(wf, o, n)
    qdd_o, o = _take(wf, o, n)
    xd, o = _take(wf, o, 3)
    Jt, o = _take(wf, o, 6 * n)
    G, o = _take(wf, o, 36)
    y, o = _take(wf, o, 6)
    tx, o = _take(wf, o, 3)
    tR, o = _take(wf, o, 9)
    tJ, o = _take(wf, o, 6 * n)
    tv, o = _take(wf, o, 3)
    tw, o = _take(wf, o, 3)
    ta, o = _take(wf, o, 3)
    tal, o = _take(wf, o, 3)
    v_r, o = _take(wf, o, C)
    pair, oi = _take(wi, 0, M)
    kind, oi = _take(wi, oi, M)
    blo, oi = _take(wi, oi, n)
    bhi, oi = _take(wi, oi, n)
    return (P0.reshape((N, 3)), P1.reshape((N, 3)), Rad, d_c, d_j, r, r_plus, dphi, J_r.reshape((M, n)),
            J.reshape((M, n)), drift, w, rpd, x_r.reshape((M, 3)), x_o.reshape((M, 3)), grad,
            qdd, sigma, psi, info, coef_a, coef_t, qdd_a, qdd_t, s1, s2, lo, hi,
            qdd_o, xd, Jt.reshape((6, n)), G.reshape((6, 6)), y,
            tx, tR.reshape((3, 3)), tJ.reshape((6, n)), tv, tw, ta, tal, v_r,
            pair, kind, blo, bhi, o, oi)


class FusedWorkspace:
    """Everything :func:`fused_vic_tick` writes, preallocated once per pair-table size: one float64
    and one int64 buffer, cut into the views of :func:`workspace_fields`. The tick then allocates
    nothing of its own but LAPACK's SVD workspace and the link/tool kernels' few small arrays, and
    hands back scalars only (boxing a returned array costs ~0.5 us; the old tick returned 30).

    The views are overwritten by the next tick: :meth:`views` of a :meth:`copy` for anything that
    must outlive it (``serial`` counts the ticks written)."""

    def __init__(self, n: int, C: int, K: int, P: int, wf=None, wi=None):
        self.dims = (n, C, K, P)
        floats, ints = workspace_fields(n, C, K, P)
        self.nf = sum(int(np.prod(s)) for _, s in floats)
        self.ni = sum(int(np.prod(s)) for _, s in ints)
        self.wf = np.zeros(self.nf) if wf is None else wf
        self.wi = np.zeros(self.ni, np.int64) if wi is None else wi
        self.names = tuple(f for f, _ in floats) + tuple(f for f, _ in ints)
        self.serial = 0

    def copy(self) -> "FusedWorkspace":
        ws = FusedWorkspace(*self.dims, wf=self.wf.copy(), wi=self.wi.copy())
        ws.serial = self.serial
        return ws

    def views(self) -> dict:
        """Name -> view (numpy), as :func:`_carve` cuts them; checks both agree on the sizes."""
        *vs, of, oi = _carve(self.wf, self.wi, *self.dims)
        if (of, oi) != (self.nf, self.ni):
            raise AssertionError(f"workspace layout mismatch: carve {(of, oi)} != fields {(self.nf, self.ni)}")
        return dict(zip(self.names, vs))


@njit(**_JIT)
def fused_vic_tick(
    wf, wi, H, J_in, dJ_in, q, qd,
    obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
    q_ref, x_ref, xd_ref, xdd_ref, has_ref, dt,
    p_tool, R_tool,
    cap_link, cap_a, cap_b, cap_r, support,
    ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
    q_min, q_max, dbar_C, dbar_self, dbar_J, phi_code, use_env, min_cd,
    task_code, gains,
    k_r, b_r, sigma_thre, psi_code, qd_thre, a_max, use_amax,
    box_q_min, box_q_max, box_v_max, box_a_max, use_box,
    use_ssm, ssm_T_r, ssm_unc, ssm_band, ssm_iso_speed,
):
    """One VIC tick in one call: link twists and tool state (app.robot._kernels), the risk space
    (app.risk._kernels), the task's qdd_o, the joint-limit box, the law and SSM, written into the
    :class:`FusedWorkspace` buffers ``wf, wi``. Per-tick inputs first, then the ones fixed for a
    ControlTick and table. Returns the scalars of :class:`FusedTick`. Nothing here re-states the
    maths."""
    n = q.shape[0]
    qq = 0.0
    for i in range(n):
        qq += q[i] * q[i] + qd[i] * qd[i]
    if not np.isfinite(qq):  # any NaN/inf in the state: nothing below runs (the caller holds)
        return 0, 0, 1.0, True, _R_O, np.inf, np.inf, np.inf, 0.0, 0.0, np.inf, 0.0, -1, FAULT_STATE
    (P0, P1, Rad, d_c, d_j, r, r_plus, dphi, J_r, Jrows, drift, w, rpd, x_r, x_o, grad,
     qdd, sigma, psi, info, coef_a, coef_t, qdd_a, qdd_t, s1, s2, lo, hi,
     qdd_o, xd, Jt, G, y, tx, tR, tJ, tv, tw, ta, tal, v_r,
     pair, kind, blo, bhi, _, _) = _carve(wf, wi, n, cap_link.shape[0], obs_r.shape[0], ia.shape[0])
    R, p, J, dJ, V, A = link_kernel(H, J_in, dJ_in, qd)
    m, min_obs, min_self, closest_d = risk_rows_into(
        P0, P1, Rad, d_c, d_j, pair, kind, r, r_plus, dphi, J_r, Jrows, drift, w, rpd, x_r, x_o, grad,
        cap_link, cap_a, cap_b, cap_r, R, p,
        obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
        ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
        J, V, A, support, q, qd, q_min, q_max,
        dbar_C, dbar_self, dbar_J, phi_code, use_env, min_cd,
    )
    x, Rt, Jx, v, omega, a_drift, alpha_drift = tool_kernel(R[n], p[n], p_tool, R_tool, J, V[n], A[n])
    tx[:] = x
    tR[:] = Rt
    tJ[:] = Jx
    tv[:] = v
    tw[:] = omega
    ta[:] = a_drift
    tal[:] = alpha_drift
    if task_code == TASK_JOINT:
        for i in range(n):
            qdd_o[i] = -gains[0] * (q[i] - q_ref[i]) - gains[1] * qd[i]
        for i in range(3):
            acc = 0.0
            for k in range(n):
                acc += Jx[i, k] * qd[k]
            xd[i] = acc
    else:
        cartesian_task_into(
            qdd_o, xd, Jt, G, y, Jx, x, xd_ref, xdd_ref, x_ref, a_drift, omega, alpha_drift, qd,
            gains[0], gains[1], gains[2], gains[3], gains[4], gains[5] * orientation_weight(r[:m], J_r[:m]),
            q, q_ref, gains[6],
        )
    if use_box:
        acceleration_box_into(lo, hi, blo, bhi, q, qd, dt, box_q_min, box_q_max, box_v_max, box_a_max)
    k, b_f, sat, region = vic_law_into(
        qdd, sigma, psi, info, coef_a, coef_t, qdd_a, qdd_t, s1, s2,
        Jrows[:m], r_plus[:m], drift[:m], w[:m], qd, qdd_o,
        k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax, lo, hi, blo, bhi, use_box,
    )
    if use_ssm:
        margin, scale, spair = ssm_margin_into(v_r, R, p, V, cap_link, cap_a, cap_b, obs_va, obs_vb, d_c, ia, obs_idx,
                                               n_obs_pairs, qd, box_a_max, ssm_T_r, ssm_unc, ssm_band, ssm_iso_speed)
    else:
        margin, scale, spair = np.inf, 1.0, -1
    rp2 = 0.0
    for i in range(m):
        rp2 += r_plus[i] * r_plus[i]
    err = 0.0
    if has_ref:
        for i in range(3):
            err += (x[i] - x_ref[i]) ** 2
    qq = 0.0
    for i in range(n):
        qq += qdd[i] * qdd[i]
    return (m, k, b_f, sat, region, min_obs, min_self, closest_d, np.sqrt(rp2), np.sqrt(err),
            margin, scale, spair, FAULT_NONE if np.isfinite(qq) else FAULT_COMMAND)
