r"""Original controllers qdd_o (paper §3: "the robot is originally stabilized with qdd_o(q, qd)").

* :class:`JointImpedance` — hold (or track) a joint pose: ``qdd_o = qdd_ref - K_q (q - q_ref) - B_q (qd - qd_ref)``.
* :class:`CartesianImpedance` — position impedance of the tool point along a reference (eq 32's
  form): ``qdd_o = J_x^# (xdd_r - K_x e - B_x ed - Jdot_x qd)`` with the orientation under pure
  damping ``-B_w omega`` (§4.3, "for numerical stability"), and joint damping ``-B_null qd`` in
  the task's null space so the original dynamics stays stable (the Theorem's assumption).
  ``J^#`` is a damped least-squares inverse. The orientation rows are weighted by
  :func:`orientation_weight` ``beta = 1 - clip(max r_i / 0.1, 0, 1)``: they fade out continuously as
  a risk grows (so the avoidance can use the wrist) instead of switching off when the first
  pair activates, which made qdd_o jump while Psi ~ 0 — against the law's continuity (§3.3).
  Rows with a zero J_r row (a pair no joint can change) do not count.

  Two options beyond the paper's form, both off by default here (the paper's, which
  ``riskspace reproduce`` runs) and on in ``serve``/``evaluate`` (app.runtime.params):
  ``W_ori`` scales the orientation rows (``beta W_ori``): at ``W_ori = 0`` the position is solved
  alone (``J_v^#``) and the orientation lives in the null space. Solved together, a wrist
  singularity of the 6 x n ``J_x`` -- which the 3 x n position Jacobian does not share (measured on
  this arm after an avoidance: sigma_min 0.001 against 0.19) -- lets the DLS damping eat the
  position command: at K_x = 25 the tool was still 7 cm off 1 s after the obstacle left (6 mm
  expected of the critically damped error), and at K_x >= 50 a joint ran into its speed limit,
  where the task's scaling drops the whole task (app.control.limits) and the arm coasts.
  ``K_null`` adds a posture stiffness toward ``q_posture_rad`` in the null space,
  ``N (-B_null qd - K_null (q - q_posture))``: with damping alone the acceleration-level inverse's
  self-motion drifts the posture from cycle to cycle (0.002 rad per triangle at W_ori = 1, 0.06 rad
  at W_ori = 0.1) and leaves it wherever an avoidance pushed it; with K_null = 6.25 (critically
  damped with B_null = 5) the posture repeats cycle for cycle.

Each returns :class:`TaskTerms`, which also carries the Cartesian quantities the baselines (34),
(35) and the reports use.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from app.errors import ParamError
from app.control.trajectory import FixedPoint, Reference, scaled_reference


@dataclass(frozen=True)
class TaskTerms:
    qdd_o: np.ndarray  # (n,)
    x_m: np.ndarray  # tool point
    xd_m_s: np.ndarray
    ref: Reference
    J_x: np.ndarray  # (3, n) tool point linear Jacobian
    tracking_error_m: float


#: the tasks' codes in the fused compiled tick (``kernel_args()[0]``; app.control._kernels)
TASK_JOINT, TASK_CARTESIAN = 0, 1

#: the risk over which the orientation rows fade out (r = 0.1: 2.5 cm inside a 25 cm buffer)
ORIENTATION_FADE_R = 0.1


def orientation_weight(risk) -> float:
    """``beta = 1 - clip(max r_i / ORIENTATION_FADE_R, 0, 1)`` over the active rows whose J_r row is not zero: 1 at
    the activation boundary (r = 0), so qdd_o is continuous in the risk (compiled twin:
    app.control._kernels.orientation_weight)."""
    if risk is None or risk.m == 0:
        return 1.0
    live = np.any(risk.J_r != 0.0, axis=1)
    worst = float(risk.r[live].max()) if np.any(live) else 0.0
    return 1.0 - min(max(worst / ORIENTATION_FADE_R, 0.0), 1.0)


def dls_inverse(J: np.ndarray, damping: float) -> np.ndarray:
    """Damped least-squares inverse ``J^T (J J^T + lambda^2 I)^-1``."""
    m = J.shape[0]
    return J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(m), np.eye(m))


def _positive(name: str, v: float, allow_zero: bool = False) -> None:
    ok = isinstance(v, (int, float)) and np.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ParamError(name, f"must be a finite number {'>=' if allow_zero else '>'} 0, got {v!r}")


@dataclass(frozen=True)
class JointImpedance:
    q_ref_rad: np.ndarray
    K_q: float = 100.0
    B_q: float = 20.0
    name: str = "joint_impedance"

    def __post_init__(self):
        _positive("K_q", self.K_q, allow_zero=True)
        _positive("B_q", self.B_q)
        q = np.array(self.q_ref_rad, dtype=float)
        if q.ndim != 1 or not np.all(np.isfinite(q)):
            raise ParamError("q_ref_rad", f"need a finite joint vector, got {self.q_ref_rad!r}")
        object.__setattr__(self, "q_ref_rad", q)
        object.__setattr__(self, "_gains", np.array([self.K_q, self.B_q], float))

    def with_gains(self, **kw) -> "JointImpedance":
        return replace(self, **kw)

    def kernel_args(self, t_s: float, speed_scale: float = 1.0):
        """(task code, gains, q_ref, reference) for the fused compiled tick."""
        return TASK_JOINT, self._gains, self.q_ref_rad, None

    def terms(self, robot, kin, tool, t_s: float, beta: float = 1.0, speed_scale: float = 1.0) -> TaskTerms:
        qdd = -self.K_q * (kin.q - self.q_ref_rad) - self.B_q * kin.qd
        ref = FixedPoint(tool.x_m).at(t_s)
        return TaskTerms(qdd, tool.x_m, tool.J_x[:3] @ kin.qd, ref, tool.J_x[:3], 0.0)


@dataclass(frozen=True)
class CartesianImpedance:
    trajectory: object  # .at(t) -> Reference
    K_x: float = 10.0
    B_x: float = 6.3246  # critically damped with K_x = 10 (paper §4.2)
    B_w: float = 5.0  # orientation: pure damping
    B_null: float = 5.0  # joint damping in the task's null space
    dls_damping: float = 0.02
    #: weight of the orientation rows against the position rows in the damped least squares
    #: (multiplies beta): 1, the paper's (position and orientation solved together); < 1 puts the
    #: position first, so a wrist singularity of the 6 x n J_x (which the 3 x n position Jacobian
    #: does not share) no longer stalls the position task (see the module docstring)
    W_ori: float = 1.0
    #: joint stiffness toward ``q_posture_rad`` in the task's null space (with B_null: a posture
    #: impedance): 0, the paper's (damping only; the null space then drifts by the self-motion of
    #: the acceleration-level inverse, and does not come back after an avoidance)
    K_null: float = 0.0
    q_posture_rad: object = None  # (n,) or None (no posture: K_null acts on nothing)
    name: str = "cartesian_impedance"

    def __post_init__(self):
        for f in ("K_x", "B_x", "B_w", "B_null", "dls_damping", "W_ori", "K_null"):
            _positive(f, getattr(self, f), allow_zero=f != "B_x")
        if self.W_ori > 1.0:
            raise ParamError("W_ori", f"must be in [0, 1], got {self.W_ori!r}")
        if self.q_posture_rad is not None:
            q = np.array(self.q_posture_rad, dtype=float)
            if q.ndim != 1 or not np.all(np.isfinite(q)):
                raise ParamError("q_posture_rad", f"need a finite joint vector, got {self.q_posture_rad!r}")
            q.setflags(write=False)
            object.__setattr__(self, "q_posture_rad", q)
        object.__setattr__(self, "_gains", np.array([self.K_x, self.B_x, self.B_w, self.B_null, self.dls_damping,
                                                     self.W_ori, self.K_null if self.q_posture_rad is not None else 0.0],
                                                    float))

    def with_gains(self, **kw) -> "CartesianImpedance":
        return replace(self, **kw)

    def kernel_args(self, t_s: float, speed_scale: float = 1.0):
        return TASK_CARTESIAN, self._gains, self.q_posture_rad, scaled_reference(self.trajectory, t_s, speed_scale)

    def _q_err(self, q):
        return np.zeros_like(q) if self.q_posture_rad is None else q - self.q_posture_rad

    def terms(self, robot, kin, tool, t_s: float, beta: float = 1.0, speed_scale: float = 1.0) -> TaskTerms:
        """qdd_o (compiled, app.control._kernels.cartesian_task; :meth:`terms_numpy` is the oracle).
        ``t_s`` is the task's phase and ``speed_scale`` the rate at which it advances (SSM)."""
        from app.control._kernels import cartesian_task

        ref = scaled_reference(self.trajectory, t_s, speed_scale)
        qdd, xd = cartesian_task(
            tool.J_x, tool.x_m, ref.xd_m_s, ref.xdd_m_s2, ref.x_m, tool.a_drift_m_s2, tool.omega_rad_s,
            tool.alpha_drift_rad_s2, kin.qd, float(self.K_x), float(self.B_x), float(self.B_w), float(self.B_null),
            float(self.dls_damping), float(beta * self.W_ori), self._q_err(kin.q), float(self._gains[6]),
        )
        e = tool.x_m - ref.x_m
        return TaskTerms(qdd, tool.x_m, xd, ref, tool.J_x[:3], float(np.sqrt(e @ e)))

    def terms_numpy(self, robot, kin, tool, t_s: float, beta: float = 1.0, speed_scale: float = 1.0) -> TaskTerms:
        ref = scaled_reference(self.trajectory, t_s, speed_scale)
        Jv = tool.J_x[:3]
        xd = Jv @ kin.qd
        e = tool.x_m - ref.x_m
        ed = xd - ref.xd_m_s
        acc = ref.xdd_m_s2 - self.K_x * e - self.B_x * ed - tool.a_drift_m_s2
        beta = beta * self.W_ori
        Jt = np.vstack([Jv, beta * tool.J_x[3:]])
        rhs = np.concatenate([acc, beta * (-self.B_w * tool.omega_rad_s - tool.alpha_drift_rad_s2)])
        Jinv = dls_inverse(Jt, self.dls_damping)
        N = np.eye(robot.n) - Jinv @ Jt
        qdd = Jinv @ rhs + N @ (-self.B_null * kin.qd - self._gains[6] * self._q_err(kin.q))
        return TaskTerms(qdd, tool.x_m, xd, ref, Jv, float(np.linalg.norm(e)))
