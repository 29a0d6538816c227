r"""RiskSpace: potential collisions, risks r, r_+ = phi(r), J = J_phi J_r and the drift (eqs 2-11).

Pairs (eq 2), enumerated once per obstacle count:

* ``C_c`` obstacle pairs: every robot capsule against every obstacle capsule, buffer ``dbar_C_m``;
* ``C_c`` self pairs: robot capsule pairs not disabled by the SRDF, buffer ``dbar_self_m``;
* ``C_j`` joint-limit pairs: both sides of every joint (eq 5's duplication), buffer ``dbar_J_rad``.

For pair i with distance ``d_i`` (surface distance for capsules, distance to the limit for joints)
and buffer ``dbar_i`` the risk is (eq 5)

.. math:: r_i = (\bar d_i - d_i) / \bar d_i, \quad \text{active iff } d_i \le \bar d_i,

so only active pairs are rows (m varies tick to tick). ``d_i <= 0`` is contact; there r_i >= 1
and phi is continued polynomially so the risk keeps growing (documented in app.risk.shaping).

Rows of J_r: eq (8) for C_c, ``-dbar^-1 dhat^T (j_2 - j_1)`` with ``x_1, x_2`` the closest points of
the capsules' centre lines (the spherically extended segments' "vertices"), ``j_1, j_2`` their
point Jacobians; eq (9) for C_j, ``-dbar^-1 dd/dq = -+ e_j / dbar``.

Drift ``c`` (what eq 7 adds to ``J qdd``): ``rdd_+ = J qdd + c`` with

.. math:: c_i = \phi''(r_i)\,\dot r_i^2 + \phi'(r_i)\,\ddot r_{i,\mathrm{drift}}

(eq 10 for the first term), and, for C_c rows, eq (11) applied to ``qd``:

.. math:: \ddot r_{i,\mathrm{drift}} = -\bar d_i^{-1}\big[\|d_i\|^{-1}
          \|(I - \hat d\hat d^T) v_{rel}\|^2 + \hat d^T a_{rel}\big],

``v_rel = (j_2 - j_1) qd``, ``a_rel = d/dt(j_2 - j_1) qd``. Eq (11) as printed says "if P_i in C_j";
that is a typo: this is the C_c formula and C_j rows have ``Jdot_r = 0``.

What the drift is, exactly: eq (11) with the witness points *frozen in their link frames* over
the tick (the paper says so at the end of §3.2: the witness points' own sliding along the
capsules is neglected), i.e. ``d/dt(j_2 - j_1)`` is the time variation of the point Jacobians
at fixed body points, plus the centripetal term of the rotating normal. It is not the exact
``J̇q̇`` of the distance function: when the witness points slide (a capsule rolling along
another), the true second derivative of ``d`` differs by the sliding terms. Their size on random
scenes is measured in ``tests/test_risk.py::test_drift_frozen_witness_error_is_small`` (finite
differences of ``r_+`` along the motion against ``J q̈ + c``).

Moving obstacles (paper §3.2, behind ``obstacle_velocity``): the obstacle's witness point velocity
and acceleration enter ``v_rel``/``a_rel``; the part of ``rd_+`` not produced by ``qd`` is ``w``,
so ``rd_+ = J qd + w``. With the switch off, ``w = 0`` and ``c = Jdot qd`` exactly (eqs 10-11).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app import ranges
from app.backend import Backend, require
from app.errors import NonFiniteError, ParamError
from app.geometry.capsules import ObstacleCapsules
from app.geometry.distance import segment_distances
from app.geometry.vec import cross, rowdot
from app.risk.shaping import PHI_CODES, PHI_PRESETS, phi

KIND_OBSTACLE, KIND_SELF, KIND_JOINT_LOWER, KIND_JOINT_UPPER = 0, 1, 2, 3
KIND_NAMES = ("obstacle", "self", "joint_lower", "joint_upper")
#: Centre-line distances below this are clamped in eq (11)'s ||d||^-1 (crossing centre lines).
MIN_CENTRE_DIST_M = 1e-6


@dataclass(frozen=True)
class RiskParams:
    """Buffer sizes and the phi preset. Defaults: paper §4.3 (dbar_C = 25 cm, dbar_J = 10 deg)."""

    dbar_C_m: float = 0.25
    dbar_self_m: float = 0.05
    dbar_J_rad: float = float(np.deg2rad(10.0))
    phi: str = "paper"
    obstacle_velocity: bool = False

    def __post_init__(self):
        ranges.check(self, ("dbar_C_m", "dbar_self_m", "dbar_J_rad"))  # app.ranges.RANGES
        if self.phi not in PHI_PRESETS:
            raise ParamError("phi", f"unknown preset {self.phi!r}; choose one of {', '.join(PHI_PRESETS)}")
        if not isinstance(self.obstacle_velocity, bool):
            raise ParamError("obstacle_velocity", f"must be true or false, got {self.obstacle_velocity!r}")


@dataclass(frozen=True)
class RiskState:
    """The risk space at one tick. Rows (m of them) are the active pairs only."""

    pair: np.ndarray  # (m,) index into the pair table of this tick
    kind: np.ndarray  # (m,) KIND_*
    r: np.ndarray  # (m,) eq 5
    r_plus: np.ndarray  # (m,) eq 3
    dphi: np.ndarray  # (m,) phi'(r), the diagonal of J_phi
    J_r: np.ndarray  # (m, n) eqs 8, 9
    J: np.ndarray  # (m, n) J_phi J_r (eq 6)
    drift: np.ndarray  # (m,) c with rdd_+ = J qdd + c (Jdot qd, eqs 10-11, + obstacle terms)
    w: np.ndarray  # (m,) obstacle part of rd_+ (0 unless obstacle_velocity)
    r_plus_dot: np.ndarray  # (m,) rd_+ = J qd + w
    x_robot_m: np.ndarray  # (m, 3) witness point on the robot (centre line; NaN for joint rows)
    x_other_m: np.ndarray  # (m, 3) witness point on the obstacle / other link (NaN for joint rows)
    d_cart_m: np.ndarray  # (Pc,) surface distance of every Cartesian pair (obstacle + self)
    d_joint_rad: np.ndarray  # (2n,) distance to every joint limit (lower then upper)
    min_obstacle_distance_m: float  # inf without obstacles
    min_self_distance_m: float
    closest_grad_d: np.ndarray  # (n,) d(distance)/dq of the closest obstacle pair on movable geometry
    closest_distance_m: float  # its distance (inf if none); fixed geometry (the pedestal, the
    # shoulder sphere on joint 1's axis: RobotCapsules.movable) is left out

    @property
    def m(self) -> int:
        return int(self.r.shape[0])

    @property
    def r_plus_norm(self) -> float:
        return float(np.sqrt(self.r_plus @ self.r_plus)) if self.m else 0.0

    @classmethod
    def of_rows(cls, rows) -> "RiskState":
        """From the compiled kernel's :class:`~app.risk._kernels.RiskRows` (same field names, plus ``m``)."""
        f = rows._asdict()
        del f["m"]
        for k in ("min_obstacle_distance_m", "min_self_distance_m", "closest_distance_m"):
            f[k] = float(f[k])
        return cls(**f)


class RiskSpace:
    """Enumerates C = C_c u C_j for the robot and an obstacle set and evaluates eqs 3-11.

    ``backend`` (:class:`app.backend.Backend`): ``NUMBA`` (compiled fused kernel,
    app.risk._kernels, the control loop's default), ``NUMPY`` (the vectorised reference
    implementation below, the test oracle) or ``COAL`` (the numpy path with coal computing the
    distances; benchmarks only).
    """

    def __init__(self, robot, backend: Backend = Backend.NUMBA):
        self.backend = require(backend)
        self.robot = robot
        caps = robot.capsules
        self.n = robot.n
        self.n_robot_caps = int(caps.radius_m.shape[0])
        self._self_pairs = caps.self_pairs
        self._tables: dict[int, _PairTable] = {}
        # Obstacles live on a pseudo-link with no support and no motion from q.
        n = self.n
        self._support = np.vstack([robot.support, np.zeros((1, n), dtype=bool)]).astype(float)
        self._z6 = np.zeros((1, 6))

    def table(self, n_obstacles: int) -> "_PairTable":
        t = self._tables.get(n_obstacles)
        if t is None:
            t = _PairTable.build(self.robot, self._self_pairs, n_obstacles)
            self._tables[n_obstacles] = t
        return t

    def evaluate(self, kin, obstacles: ObstacleCapsules, params: RiskParams) -> RiskState:
        """All pairs' distances and the active rows' r, r_+, J, drift and w at ``kin``."""
        if self.backend is Backend.NUMBA:
            return self._evaluate_numba(kin, obstacles, params)
        if self.backend is Backend.COAL:
            from app.geometry.coal_reference import coal_segment_distances

            return self._evaluate_numpy(kin, obstacles, params, coal_segment_distances)
        return self._evaluate_numpy(kin, obstacles, params, segment_distances)

    def _evaluate_numba(self, kin, obstacles: ObstacleCapsules, params: RiskParams) -> RiskState:
        from app.risk._kernels import risk_kernel

        robot, caps = self.robot, self.robot.capsules
        tab = self.table(obstacles.count)
        rows = risk_kernel(
            caps.link, caps.a_link_m, caps.b_link_m, caps.radius_m,
            kin.R_world_link, kin.p_world_link,
            obstacles.a_m, obstacles.b_m, obstacles.radius_m,
            obstacles.va_m_s, obstacles.vb_m_s, obstacles.aa_m_s2, obstacles.ab_m_s2,
            tab.ia, tab.ib, tab.link_a, tab.link_b, tab.obstacle_index, tab.n_obstacle_pairs, tab.movable,
            kin.J_world, kin.V_world_link, kin.A_world_link, self._support,
            kin.q, kin.qd, robot.q_min_rad, robot.q_max_rad,
            float(params.dbar_C_m), float(params.dbar_self_m), float(params.dbar_J_rad),
            PHI_CODES[params.phi], bool(params.obstacle_velocity), MIN_CENTRE_DIST_M,
        )
        return RiskState.of_rows(rows)

    def _evaluate_numpy(self, kin, obstacles: ObstacleCapsules, params: RiskParams, distance_fn) -> RiskState:
        robot, n = self.robot, self.n
        q, qd = kin.q, kin.qd
        K = obstacles.count
        tab = self.table(K)
        ra, rb = robot.capsules_world(kin)
        P0 = np.concatenate([ra, obstacles.a_m])
        P1 = np.concatenate([rb, obstacles.b_m])
        R = np.concatenate([robot.capsules.radius_m, obstacles.radius_m])
        ia, ib = tab.ia, tab.ib
        dist = distance_fn(P0[ia], P1[ia], R[ia], P0[ib], P1[ib], R[ib])
        dbar_c = np.where(tab.is_obstacle, params.dbar_C_m, params.dbar_self_m)
        d_c = dist.d_m
        act_c = np.flatnonzero(d_c <= dbar_c)

        d_lo = q - robot.q_min_rad
        d_hi = robot.q_max_rad - q
        d_j = np.concatenate([d_lo, d_hi])
        act_j = np.flatnonzero(d_j <= params.dbar_J_rad)

        # --- Cartesian rows (eqs 8, 11)
        nh = dist.n_ab[act_c]
        xa = dist.x_a[act_c]
        xb = dist.x_b[act_c]
        la = tab.link_a[act_c]
        lb = tab.link_b[act_c]
        dbar = dbar_c[act_c]
        V = np.vstack([kin.V_world_link, np.zeros((1, 6))])
        A = np.vstack([kin.A_world_link, np.zeros((1, 6))])
        Wa = np.hstack([nh, cross(xa, nh)])
        Wb = np.hstack([nh, cross(xb, nh)])
        JW = kin.J_world
        Jd = (Wb @ JW) * self._support[lb] - (Wa @ JW) * self._support[la]  # dd/dq = nh^T (j_b - j_a)
        va = V[la, :3] + cross(V[la, 3:], xa)
        vb = V[lb, :3] + cross(V[lb, 3:], xb)
        aa = A[la, :3] + cross(A[la, 3:], xa) + cross(V[la, 3:], va)
        ab = A[lb, :3] + cross(A[lb, 3:], xb) + cross(V[lb, 3:], vb)
        v_env = np.zeros_like(vb)
        if params.obstacle_velocity and K:
            obs = tab.obstacle_index[act_c]
            sel = obs >= 0
            if np.any(sel):
                t = dist.t[act_c][sel][:, None]
                o = obs[sel]
                v_env[sel] = (1.0 - t) * obstacles.va_m_s[o] + t * obstacles.vb_m_s[o]
                ab = ab.copy()
                ab[sel] += (1.0 - t) * obstacles.aa_m_s2[o] + t * obstacles.ab_m_s2[o]
        v_rel = vb - va + v_env
        dd = rowdot(nh, v_rel)
        v_perp = v_rel - nh * dd[:, None]
        cdist = np.maximum(dist.centre_dist_m[act_c], MIN_CENTRE_DIST_M)
        ddd_drift = rowdot(nh, ab - aa) + rowdot(v_perp, v_perp) / cdist
        dd_env = rowdot(nh, v_env)

        # --- joint-limit rows (eq 9; Jdot_r = 0)
        mj = act_j.shape[0]
        jj = act_j % n
        sgn = np.where(act_j < n, 1.0, -1.0)  # dd/dq_j: +1 for the lower side, -1 for the upper side
        Jd_j = np.zeros((mj, n))
        Jd_j[np.arange(mj), jj] = sgn

        # --- stack, eq 5, then phi (eqs 3, 6, 10)
        dbar_all = np.concatenate([dbar, np.full(mj, params.dbar_J_rad)])
        d_all = np.concatenate([d_c[act_c], d_j[act_j]])
        r = (dbar_all - d_all) / dbar_all
        J_r = -np.vstack([Jd, Jd_j]) / dbar_all[:, None]
        r_dot = -np.concatenate([dd, sgn * qd[jj]]) / dbar_all
        r_dot_env = -np.concatenate([dd_env, np.zeros(mj)]) / dbar_all
        rdd_drift = -np.concatenate([ddd_drift, np.zeros(mj)]) / dbar_all
        r_plus, dphi, ddphi = phi(r, params.phi)
        J = dphi[:, None] * J_r
        drift = ddphi * r_dot * r_dot + dphi * rdd_drift
        w = dphi * r_dot_env

        nan3 = np.full((mj, 3), np.nan)
        obs_d = d_c[: tab.n_obstacle_pairs]
        self_d = d_c[tab.n_obstacle_pairs :]
        grad = np.zeros(n)
        movable = np.flatnonzero(tab.movable[: tab.n_obstacle_pairs])
        closest = float("inf")
        if movable.size:
            i = int(movable[np.argmin(obs_d[movable])])
            closest = float(obs_d[i])
            ni, xi = dist.n_ab[i], dist.x_a[i]
            grad = -(np.concatenate([ni, cross(xi, ni)]) @ JW) * self._support[tab.link_a[i]]
        return RiskState(
            pair=np.concatenate([act_c, tab.n_cart + act_j]),
            kind=np.concatenate([tab.kind[act_c], np.where(act_j < n, KIND_JOINT_LOWER, KIND_JOINT_UPPER)]),
            r=r,
            r_plus=r_plus,
            dphi=dphi,
            J_r=J_r,
            J=J,
            drift=drift,
            w=w,
            r_plus_dot=dphi * r_dot,
            x_robot_m=np.vstack([xa, nan3]),
            x_other_m=np.vstack([xb, nan3]),
            d_cart_m=d_c,
            d_joint_rad=d_j,
            min_obstacle_distance_m=float(obs_d.min()) if obs_d.size else float("inf"),
            min_self_distance_m=float(self_d.min()) if self_d.size else float("inf"),
            closest_grad_d=grad,
            closest_distance_m=closest,
        )


@dataclass(frozen=True)
class _PairTable:
    """Index arrays of the Cartesian pairs for a given obstacle count (a = robot side)."""

    ia: np.ndarray
    ib: np.ndarray
    link_a: np.ndarray
    link_b: np.ndarray
    kind: np.ndarray
    is_obstacle: np.ndarray
    obstacle_index: np.ndarray  # index into the obstacle set, -1 for self pairs
    n_cart: int
    n_obstacle_pairs: int  # obstacle pairs come first in the table
    names: tuple[str, ...]
    movable: np.ndarray  # (P,) bool: the robot capsule of the pair is movable (RobotCapsules.movable)

    @staticmethod
    def build(robot, self_pairs: np.ndarray, K: int) -> "_PairTable":
        C = int(robot.capsules.radius_m.shape[0])
        n = robot.n
        oa = np.repeat(np.arange(C), K)
        ob = np.tile(np.arange(K), C)
        ia = np.concatenate([oa, self_pairs[:, 0]]).astype(np.int64)
        ib = np.concatenate([C + ob, self_pairs[:, 1]]).astype(np.int64)
        link = robot.capsules.link
        link_a = link[ia]
        link_b = np.concatenate([np.full(oa.shape[0], n + 1), link[self_pairs[:, 1]]]).astype(np.int64)
        is_obs = np.concatenate([np.ones(oa.shape[0], bool), np.zeros(self_pairs.shape[0], bool)])
        kind = np.where(is_obs, KIND_OBSTACLE, KIND_SELF)
        names = tuple(
            [f"{robot.capsules.names[i]}~obstacle{j}" for i, j in zip(oa, ob)]
            + [f"{robot.capsules.names[i]}~{robot.capsules.names[j]}" for i, j in self_pairs]
        )
        return _PairTable(
            ia, ib, link_a, link_b, kind, is_obs,
            np.concatenate([ob, np.full(self_pairs.shape[0], -1)]).astype(np.int64),
            int(ia.shape[0]), int(oa.shape[0]), names,
            np.asarray(robot.capsules.movable, dtype=np.bool_)[ia].copy(),
        )

    def pair_name(self, robot, pair: int) -> str:
        if pair < self.n_cart:
            return self.names[pair]
        j = pair - self.n_cart
        side = "lower" if j < robot.n else "upper"
        return f"{robot.joint_names[j % robot.n]}:{side}_limit"


def check_state_finite(q: np.ndarray, qd: np.ndarray) -> None:
    if not np.isfinite(q @ q + qd @ qd):  # any NaN/inf (or an absurd overflow) poisons the sum
        raise NonFiniteError("robot state q/qd contains NaN or inf")
