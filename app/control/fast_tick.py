"""The fused compiled tick for the virtual impedance controller (the live loop's hot path).

It composes the compiled kernels that each have a numpy oracle — link twists and tool state
(app.robot.model), the risk space (app.risk.kernel), the task's qdd_o and the law
(app.control.kernels) — in a single numba call, so the Python-level dispatch is paid once per
tick instead of five times. Nothing here re-states the maths; ``tests/test_control_kernels.py``
checks the fused result against the composed numpy path.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from app.control.kernels import acceleration_box, cartesian_task, orientation_weight, ssm_margin, vic_law
from app.risk.kernel import risk_kernel
from app.robot.model import _link_kernel, _tool_kernel

TASK_JOINT, TASK_CARTESIAN = 0, 1


@njit(cache=True, nogil=True, error_model="numpy")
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
    n = q.shape[0]
    R, p, J, dJ, V, A = _link_kernel(H, J_in, dJ_in, qd)
    risk = risk_kernel(
        cap_link, cap_a, cap_b, cap_r, R, p,
        obs_a, obs_b, obs_r, obs_va, obs_vb, obs_aa, obs_ab,
        ia, ib, link_a, link_b, obs_idx, n_obs_pairs, movable,
        J, V, A, support, q, qd, q_min, q_max,
        dbar_C, dbar_self, dbar_J, phi_code, use_env, min_cd,
    )
    tool = _tool_kernel(R[n], p[n], p_tool, R_tool, J, V[n], A[n])
    x, _, Jx, _, omega, a_drift, alpha_drift = tool
    if task_code == TASK_JOINT:
        qdd_o = -gains[0] * (q - q_ref) - gains[1] * qd
        xd = Jx[:3] @ qd
    else:
        qdd_o, xd = cartesian_task(
            Jx, x, xd_ref, xdd_ref, x_ref, a_drift, omega, alpha_drift, qd,
            gains[0], gains[1], gains[2], gains[3], gains[4], orientation_weight(risk[3], risk[6]),
        )
    if use_box:
        lo, hi, blo, bhi = acceleration_box(q, qd, dt, box_q_min, box_q_max, box_v_max, box_a_max)
    else:
        lo = hi = np.zeros(0)
        blo = bhi = np.zeros(0, np.int64)
    qdd, sigma, psi, b_f, sat, region, satinfo = vic_law(
        risk[7], risk[4], risk[8], risk[9], qd, qdd_o,
        k_r, b_r, sigma_thre, psi_code, qd_thre, dt, a_max, use_amax, lo, hi, blo, bhi, use_box,
    )
    if use_ssm:
        ssm = ssm_margin(R, p, V, cap_link, cap_a, cap_b, obs_va, obs_vb, risk[13], ia, obs_idx, n_obs_pairs,
                         qd, box_a_max, ssm_T_r, ssm_unc, ssm_band, ssm_iso_speed)
    else:
        ssm = (np.inf, 1.0, -1)
    return qdd, region, (sigma, psi, b_f, sat), risk, tool, qdd_o, xd, satinfo, ssm
