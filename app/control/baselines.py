r"""Simulation 3 baselines on the same interface as :class:`VirtualImpedance`.

Transpose-Jacobian (34):

.. math:: \ddot q_{TJ} = J^T(-k_r r_+ - b_r \dot r_+) + (I - J^+J) J_x^T(-K_x(x - x_r) - B_x(\dot x - \dot x_r))

Velocity level, Petric & Zlajpah [13] (35)-(36):

.. math:: \dot q_{VL} = \lambda J^\dagger v_0 + (I - \lambda J^\dagger J) J_x^\dagger(-K_x(x - x_r)),
          \quad \lambda = \min(1, (d_m / \|d_{closest}\|)^n)

with ``J`` the gradient of the closest obstacle distance (1 x n) over the links that move (the
fixed pedestal cannot avoid anything), so ``J qd_VL = lambda v_0 + (1 - lambda) J qd_task``:
away at the nominal speed v_0 once ``lambda = 1``. Our robot is driven in acceleration, so VL is
realised as the velocity servo ``qdd = (qd_VL - qd) / dt`` (the commanded velocity is reached in
one tick unless the acceleration bound intervenes). Paper values: d_m = 15 cm, n = 7, v_0 = 1,
K_x = 10, B_x = 6.3246.

The closest pair is taken over *movable* robot geometry only (RobotCapsules.movable): the
pedestal and the shoulder sphere on joint 1's axis have an identically zero distance gradient,
so with them as the closest pair VL would do nothing (λ = 1, J⁺ = 0).

Output bound (as for VIC): with joint limits the command is split into its avoidance and task
parts — TJ: ``J^T(-k_r r_+ - b_r rd_+)`` and the null-space task; VL: ``λJ⁺(v_0 - J q̇)/dt`` and
``(I - λJ⁺J)(q̇_task - q̇)/dt`` — and saturated with the task cut first (app.control.limits).
"""

from __future__ import annotations

import numpy as np

from app.control.impedance import ControlOutput, active_svd
from app.control.limits import bound_command
from app.control.regions import classify


def _bounded(ctrl, qdd_avoid, qdd_task, kin, dt_s):
    return bound_command(qdd_avoid, qdd_task, kin.q, kin.qd, dt_s, ctrl.limits, ctrl.a_max)


class TransposeJacobian:
    name = "tj"

    def __init__(self, k_r: float = 100.0, b_r: float = 20.0, K_x: float = 10.0, B_x: float = 6.3246, a_max=None,
                 limits=None):
        self.k_r, self.b_r, self.K_x, self.B_x, self.a_max, self.limits = k_r, b_r, K_x, B_x, a_max, limits

    def compute(self, risk, kin, task, dt_s: float) -> ControlOutput:
        n = kin.q.shape[0]
        J = risk.J
        f_task = -self.K_x * (task.x_m - task.ref.x_m) - self.B_x * (task.xd_m_s - task.ref.xd_m_s)
        qdd_task = task.J_x.T @ f_task
        if risk.m:
            N = np.eye(n) - np.linalg.pinv(J, rcond=1e-10) @ J
            qdd_avoid = J.T @ (-self.k_r * risk.r_plus - self.b_r * risk.r_plus_dot)
            qdd_task = N @ qdd_task
        else:
            qdd_avoid = np.zeros(n)
        qdd, sat, info = _bounded(self, qdd_avoid, qdd_task, kin, dt_s)
        _, sigma, _ = active_svd(J)
        return ControlOutput(qdd, classify(np.ones_like(sigma)), sigma, np.ones_like(sigma), 1.0, sat, saturation=info)


class VelocityLevel:
    name = "vl"

    def __init__(self, d_m: float = 0.15, n_exp: float = 7.0, v0: float = 1.0, K_x: float = 10.0, a_max=None,
                 limits=None):
        self.d_m, self.n_exp, self.v0, self.K_x, self.a_max, self.limits = d_m, n_exp, v0, K_x, a_max, limits

    def lam(self, d_closest_m: float) -> float:
        """Eq (36)."""
        if not np.isfinite(d_closest_m):
            return 0.0
        return 1.0 if d_closest_m < self.d_m else (self.d_m / d_closest_m) ** self.n_exp

    def compute(self, risk, kin, task, dt_s: float) -> ControlOutput:
        n = kin.q.shape[0]
        Jx_pinv = np.linalg.pinv(task.J_x, rcond=1e-8)
        qd_task = Jx_pinv @ (-self.K_x * (task.x_m - task.ref.x_m))
        g = risk.closest_grad_d
        gg = float(g @ g)
        lam = self.lam(risk.closest_distance_m)
        qd = kin.qd
        if gg > 1e-18 and lam > 0.0:
            Jp = g / gg  # pseudo-inverse of the 1 x n row
            # qd_VL - qd = lam J+ (v0 - J qd) + (I - lam J+ J)(qd_task - qd): avoidance + task
            qdd_avoid = lam * Jp * (self.v0 - float(g @ qd)) / dt_s
            qdd_task = (qd_task - qd - lam * Jp * float(g @ (qd_task - qd))) / dt_s
        else:
            qdd_avoid, qdd_task = np.zeros(n), (qd_task - qd) / dt_s
        qdd, sat, info = _bounded(self, qdd_avoid, qdd_task, kin, dt_s)
        _, sigma, _ = active_svd(risk.J)
        return ControlOutput(qdd, classify(np.ones_like(sigma)), sigma, np.ones_like(sigma), 1.0, sat, saturation=info)
