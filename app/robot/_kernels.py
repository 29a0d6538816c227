"""Compiled kernels of :mod:`app.robot.model`: link placements and twists, the tool state.

``link_kernel`` splits pinocchio's placements and accumulates the link twists (serial chain);
``tool_kernel`` is :meth:`app.robot.model.RobotModel.tool_numpy` compiled (checked against it in
``tests/test_control.py``). Both are also inlined by the fused tick (app.control._kernels).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def link_kernel(H, J_in, dJ_in, qd):
    """Split the placements and accumulate the link twists: V_i = sum_{k<i} J[:, k] qd_k (serial chain)."""
    L = H.shape[0]
    n = qd.shape[0]
    R = np.ascontiguousarray(H[:, :3, :3])
    p = np.ascontiguousarray(H[:, :3, 3])
    J = np.ascontiguousarray(J_in)
    dJ = np.ascontiguousarray(dJ_in)
    V = np.zeros((L, 6))
    A = np.zeros((L, 6))
    for i in range(1, L):
        for r in range(6):
            V[i, r] = V[i - 1, r] + J[r, i - 1] * qd[i - 1]
            A[i, r] = A[i - 1, r] + dJ[r, i - 1] * qd[i - 1]
    return R, p, J, dJ, V, A


@njit(cache=True, nogil=True, error_model="numpy")
def tool_kernel(R6, p6, p_local, R_local, J, V, A):
    """The fields of :class:`app.robot.model.ToolState` (its numpy oracle: RobotModel.tool_numpy)."""
    x = R6 @ p_local + p6
    n = J.shape[1]
    Jx = np.empty((6, n))
    for k in range(n):
        # J_lin - x cross J_ang
        Jx[0, k] = J[0, k] - (x[1] * J[5, k] - x[2] * J[4, k])
        Jx[1, k] = J[1, k] - (x[2] * J[3, k] - x[0] * J[5, k])
        Jx[2, k] = J[2, k] - (x[0] * J[4, k] - x[1] * J[3, k])
        Jx[3, k] = J[3, k]
        Jx[4, k] = J[4, k]
        Jx[5, k] = J[5, k]
    w = V[3:].copy()
    v = V[:3] + np.array([w[1] * x[2] - w[2] * x[1], w[2] * x[0] - w[0] * x[2], w[0] * x[1] - w[1] * x[0]])
    al = A[3:].copy()
    a = (A[:3] + np.array([al[1] * x[2] - al[2] * x[1], al[2] * x[0] - al[0] * x[2], al[0] * x[1] - al[1] * x[0]])
         + np.array([w[1] * v[2] - w[2] * v[1], w[2] * v[0] - w[0] * v[2], w[0] * v[1] - w[1] * v[0]]))
    return x, R6 @ R_local, Jx, v, w, a, al
