r"""Capsule barrier rows of the control-barrier safety filter (:mod:`app.control.cbf`).

For every pair the risk space enumerates (:class:`app.risk.space.RiskSpace`'s pair table: each
robot capsule against each person's capsule, then the SRDF-enabled self pairs), with robot
capsule ``a`` and capsule ``b`` (a person's, or another robot link's), the surface distance is
the one the risk space uses (:mod:`app.geometry.distance`, the same compiled kernel)

.. math:: d = \|x_b - x_a\| - (r_a + r_b), \qquad \hat n = (x_b - x_a) / \|x_b - x_a\|

with ``x_a, x_b`` the closest points of the centre lines. The barrier is ``h = d - margin`` and
its rate, with the witness points frozen on their bodies (the envelope theorem: where the
closest points are unique their sliding along the centre lines changes ``d`` only to second
order; the same derivative as eq 8's ``J_r`` row, ``J_d = -d̄ J_r``),

.. math:: \dot h = J_d\,\dot q + \hat n^T v_{b,\mathrm{obs}}, \qquad
          J_d = \hat n^T \big(J_p(x_b) - J_p(x_a)\big)

where ``J_p(x)`` is the point Jacobian of the body that carries ``x`` (zero for a person's
capsule) and ``v_{b,obs} = (1 - t) v_a + t v_b`` the velocity of the person's capsule at the
witness point (the intake's filtered bone velocities; zero for self pairs). The control-barrier
condition ``ḣ + α h >= 0`` is then the linear row in ``q̇``

.. math:: J_d\,\dot q \;\ge\; b = -\alpha (d - \mathrm{margin}) - \hat n^T v_{b,\mathrm{obs}} .

Rows whose ``J_d`` is identically zero (pairs of fixed geometry: the pedestal, the shoulder
sphere on joint 1's axis, :attr:`app.robot.model.RobotCapsules.movable`) are left out: no joint
can change them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.geometry.distance import segment_distances
from app.geometry.vec import cross, rowdot


@dataclass(frozen=True)
class BarrierRows:
    """The barrier rows of one configuration (P pairs, n joints)."""

    pair: np.ndarray  # (P,) index into the risk space's pair table
    is_obstacle: np.ndarray  # (P,) bool: a person's capsule (else a self pair)
    d_m: np.ndarray  # (P,) surface distance
    J_d: np.ndarray  # (P, n) dd/dq [m/rad]
    dd_obs_m_s: np.ndarray  # (P,) n̂ᵀ v_obs: the part of ḋ the person's motion makes [m/s]
    margin_m: np.ndarray  # (P,)

    @property
    def h_m(self) -> np.ndarray:
        """The barrier ``h = d - margin``."""
        return self.d_m - self.margin_m

    def lower_bound(self, alpha_1_s: float) -> np.ndarray:
        """``b`` of ``J_d q̇ >= b``: the condition ``ḣ + α h >= 0``."""
        return -alpha_1_s * self.h_m - self.dd_obs_m_s

    def __len__(self) -> int:
        return int(self.d_m.shape[0])


class CapsuleBarriers:
    """``rows(kin, obstacles) -> BarrierRows`` for one robot and the risk space's pair tables."""

    def __init__(self, robot, risk_space, margin_m: float, self_margin_m: float):
        self.robot = robot
        self.risk_space = risk_space
        self.margin_m, self.self_margin_m = float(margin_m), float(self_margin_m)
        n = robot.n
        # link n+1: the people's pseudo-link (no joint moves it), as in the risk space
        self._support = np.vstack([robot.support, np.zeros((1, n), dtype=bool)]).astype(float)
        self._keep: dict[int, np.ndarray] = {}
        self._arrays: dict[int, tuple] = {}  # the kept pairs' index arrays, per obstacle count

    def _pairs(self, n_obstacles: int):
        tab = self.risk_space.table(n_obstacles)
        keep = self._keep.get(n_obstacles)
        if keep is None:
            movable = np.asarray(self.robot.capsules.movable, bool)
            C = movable.shape[0]
            b_movable = np.where(tab.ib < C, movable[np.minimum(tab.ib, C - 1)], False)
            keep = np.flatnonzero(movable[tab.ia] | b_movable)
            self._keep[n_obstacles] = keep
        return tab, keep

    def rows(self, kin, obstacles) -> BarrierRows:
        """The rows at ``kin`` (compiled: app.control.barriers._kernels; :meth:`rows_numpy` is the oracle)."""
        from app.control.barriers._kernels import barrier_rows

        tab, keep = self._pairs(obstacles.count)
        ar = self._arrays.get(obstacles.count)
        if ar is None:
            ar = tuple(np.ascontiguousarray(x[keep]) for x in (tab.ia, tab.ib, tab.link_a, tab.link_b, tab.obstacle_index))
            self._arrays[obstacles.count] = ar
        caps = self.robot.capsules
        d, J_d, dd_obs = barrier_rows(
            kin.R_world_link, kin.p_world_link, caps.link, caps.a_link_m, caps.b_link_m, caps.radius_m,
            obstacles.a_m, obstacles.b_m, obstacles.radius_m, obstacles.va_m_s, obstacles.vb_m_s,
            *ar, self._support, kin.J_world)
        is_obs = ar[4] >= 0
        return BarrierRows(keep, is_obs, d, J_d, dd_obs, np.where(is_obs, self.margin_m, self.self_margin_m))

    def rows_numpy(self, kin, obstacles) -> BarrierRows:
        tab, keep = self._pairs(obstacles.count)
        ra, rb = self.robot.capsules_world(kin)
        P0 = np.concatenate([ra, obstacles.a_m])
        P1 = np.concatenate([rb, obstacles.b_m])
        R = np.concatenate([self.robot.capsules.radius_m, obstacles.radius_m])
        ia, ib = tab.ia[keep], tab.ib[keep]
        dist = segment_distances(P0[ia], P1[ia], R[ia], P0[ib], P1[ib], R[ib])
        nh, xa, xb = dist.n_ab, dist.x_a, dist.x_b
        JW = kin.J_world
        # n̂ᵀ J_p(x) = n̂ᵀ(J_v + ω × x) rows = [n̂, x × n̂] J_world on the links that carry x
        Jb = (np.hstack([nh, cross(xb, nh)]) @ JW) * self._support[tab.link_b[keep]]
        Ja = (np.hstack([nh, cross(xa, nh)]) @ JW) * self._support[tab.link_a[keep]]
        obs = tab.obstacle_index[keep]
        is_obs = obs >= 0
        dd_obs = np.zeros(keep.shape[0])
        if np.any(is_obs):
            o = obs[is_obs]
            t = dist.t[is_obs][:, None]
            v = (1.0 - t) * obstacles.va_m_s[o] + t * obstacles.vb_m_s[o]
            dd_obs[is_obs] = rowdot(nh[is_obs], v)
        margin = np.where(is_obs, self.margin_m, self.self_margin_m)
        return BarrierRows(keep, is_obs, dist.d_m, Jb - Ja, dd_obs, margin)
