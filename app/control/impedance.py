r"""VirtualImpedance: the paper's control law in the risk space with the boundary layer (eqs 14-22, 33).

With the SVD of the active Jacobian ``J = U Sigma V^T`` over its k non-zero singular values,

.. math::

    \ddot q_r &= -V\Sigma^{-1}U^T(k_r r_+ + c) - b_r \dot q                           \quad (19)\\
    \bar P &= V\Psi V^T, \quad \bar N = I - \bar P                                     \quad (20)\\
    \ddot q_d &= \bar P\ddot q_r + \bar N\ddot q_o
             = \ddot q_o - V[(\Psi\Sigma^{-1})U^T(k_r r_+ + c) + \Psi V^T(\ddot q_o + b_r\dot q)] \quad (22)

with ``Psi_ii = psi(sigma_i)`` below ``sigma_thre`` and 1 above (21). ``c`` is the risk drift:
``Jdot qd`` (eqs 10-11); with obstacle motion enabled, ``c = drift + b_r w`` so that
``J qdd_d + drift = -k_r r_+ - b_r (J qd + w)`` in the controlled subspace, i.e. (16) with the
obstacle's velocity in ``rd_+``. Where Psi = I this gives ``U U^T (rdd_+ + b_r rd_+ + k_r r_+) = 0`` (24).

Variable damping (33): as printed, b_f jumps at ``qd_thre`` and *lowers* the damping just above
it. We use the continuous ``b_f = max(1, (||qd|| / qd_thre)^2)``, ``b_r = b_f b_r,desired``:
equal to 1 below the threshold, quadratic growth above (the Theorem's ``b_r = O(||qd||^c1)``).

The factor is capped at ``1 / (b_r dt)``: beyond it the explicit damping term itself would
make the sampled loop unstable (the Corollary's discrete-time argument).

Singular values count as non-zero when ``sigma_i > max(SIGMA_FLOOR, m n eps sigma_max)``.

Output bound: with joint limits (``limits``, the engine's default) the command is split as in (22)
into the avoidance ``P̄ q̈_r`` and the task ``N̄ q̈_o`` and saturated with the task cut first
(app.control.limits); without them, with ``a_max`` the whole command is scaled uniformly into the
acceleration limits (the paper's simulations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app import ranges
from app.control.limits import BIND_NAMES, NO_SATURATION, Saturation, bound_command
from app.control.regions import REGIONS, classify
from app.errors import ParamError
from app.risk.shaping import PSI_CODES, PSI_PRESETS, psi

SIGMA_FLOOR = 1e-12
_NO_LIMIT = np.ones(0)


@dataclass(frozen=True)
class VICParams:
    """Defaults from §4.3: k_r = 100, b_r = 20 (critically damped at 10 rad/s), sigma_thre = 0.01,
    qd_thre = 10 rad/s."""

    k_r: float = 100.0
    b_r: float = 20.0
    sigma_thre: float = 0.01
    psi: str = "linear"
    qd_thre_rad_s: float = 10.0

    def __post_init__(self):
        ranges.check(self, ("k_r", "b_r", "sigma_thre", "qd_thre_rad_s"))  # app.ranges.RANGES
        if self.psi not in PSI_PRESETS:
            raise ParamError("psi", f"unknown preset {self.psi!r}; choose one of {', '.join(PSI_PRESETS)}")

    @staticmethod
    def critically_damped(bandwidth_rad_s: float, **kw) -> "VICParams":
        """k_r = w^2, b_r = 2 w (damping ratio 1)."""
        return VICParams(k_r=bandwidth_rad_s**2, b_r=2.0 * bandwidth_rad_s, **kw)


@dataclass(frozen=True)
class ControlOutput:
    qdd_rad_s2: np.ndarray  # the command qdd_d, after the acceleration bound
    region: str  # eq 25
    sigma: np.ndarray  # (k,) non-zero singular values of J
    psi: np.ndarray  # (k,) diagonal of Psi
    b_f: float  # eq 33 factor
    saturated: bool  # the output bound cut the command
    fault: str | None = None  # set when the safe hold replaced the law
    saturation: Saturation = NO_SATURATION  # what the prioritised saturation cut, and why

    @property
    def k(self) -> int:
        return int(self.sigma.shape[0])

    @property
    def sigma_min(self) -> float:
        return float(self.sigma.min()) if self.sigma.size else float("nan")


def active_svd(J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``U (m,k), sigma (k,), V (n,k)`` of J over its non-zero singular values."""
    m, n = J.shape
    if m == 0:
        return np.zeros((0, 0)), np.zeros(0), np.zeros((n, 0))
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    tol = max(SIGMA_FLOOR, max(m, n) * np.finfo(float).eps * (s[0] if s.size else 0.0))
    k = int(np.count_nonzero(s > tol))
    return U[:, :k], s[:k], Vt[:k].T


def damping_factor(qd: np.ndarray, qd_thre: float, b_r: float, dt_s: float) -> float:
    """Continuous form of eq (33), capped so that the damped step stays stable in discrete
    time (``b_f b_r dt <= 1``; the cap never lowers b_f below 1)."""
    b_f = max(1.0, float(qd @ qd) / (qd_thre * qd_thre))
    return min(b_f, max(1.0, 1.0 / (b_r * dt_s)))


class VirtualImpedance:
    """Eqs (14)-(22): ``compute(risk, kin, task, dt_s) -> ControlOutput`` (compiled,
    app.control._kernels.vic_law) and :meth:`compute_numpy` (its oracle). Which one a tick uses is
    its backend's choice (:class:`app.control.tick.ControlTick`)."""

    name = "vic"

    def __init__(self, params: VICParams | None = None, a_max: np.ndarray | None = None, limits=None):
        self.params = params or VICParams()
        self.a_max = a_max
        self.limits = limits  # JointLimits: prioritised saturation (app.control.limits)

    def compute(self, risk, kin, task, dt_s: float) -> ControlOutput:
        from app.control._kernels import acceleration_box, vic_law

        p = self.params
        use = self.a_max is not None
        lim = self.limits
        if lim is not None:
            lo, hi, blo, bhi = acceleration_box(kin.q, kin.qd, float(dt_s), lim.q_min_rad, lim.q_max_rad,
                                                lim.v_max_rad_s, lim.a_max_rad_s2)
        else:
            lo = hi = _NO_LIMIT
            blo = bhi = _NO_CODES
        law = vic_law(
            risk.J, risk.r_plus, risk.drift, risk.w, kin.qd, task.qdd_o,
            float(p.k_r), float(p.b_r), float(p.sigma_thre), PSI_CODES[p.psi], float(p.qd_thre_rad_s), float(dt_s),
            self.a_max if use else _NO_LIMIT, use, lo, hi, blo, bhi, lim is not None,
        )
        return ControlOutput(law.qdd, REGIONS[law.region], law.sigma, law.psi, law.b_f, law.saturated,
                             saturation=saturation_of(law.satinfo))

    def compute_numpy(self, risk, kin, task, dt_s: float) -> ControlOutput:
        """The law as written in the paper, in numpy: the oracle of the compiled path."""
        p = self.params
        qd, qdd_o = kin.qd, task.qdd_o
        U, sigma, V = active_svd(risk.J)
        b_f = damping_factor(qd, p.qd_thre_rad_s, p.b_r, dt_s)
        b_r = b_f * p.b_r
        if sigma.size == 0:
            qdd, sat, info = self._bound(np.zeros_like(qdd_o), qdd_o, kin, dt_s)
            return ControlOutput(qdd, "S_o", sigma, sigma, b_f, sat, saturation=info)
        Psi = psi(sigma, p.sigma_thre, p.psi)
        c = risk.drift + b_r * risk.w  # w = 0 unless obstacle motion is enabled
        qdd_avoid = -V @ ((Psi / sigma) * (U.T @ (p.k_r * risk.r_plus + c)) + Psi * (V.T @ (b_r * qd)))  # P̄ q̈_r
        qdd_task = qdd_o - V @ (Psi * (V.T @ qdd_o))  # N̄ q̈_o
        qdd, sat, info = self._bound(qdd_avoid, qdd_task, kin, dt_s)
        return ControlOutput(qdd, classify(Psi), sigma, Psi, b_f, sat, saturation=info)

    def _bound(self, qdd_avoid, qdd_task, kin, dt_s):
        return bound_command(qdd_avoid, qdd_task, kin.q, kin.qd, dt_s, self.limits, self.a_max)


_NO_CODES = np.zeros(0, np.int64)


def saturation_of(info) -> Saturation:
    """The compiled kernels' ``(task scale, avoidance scale, joint, bound code)`` as a Saturation."""
    if info[0] >= 1.0 and info[1] >= 1.0:
        return NO_SATURATION
    return Saturation(float(info[0]), float(info[1]), int(info[2]), BIND_NAMES[int(info[3])])
