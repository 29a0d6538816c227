"""Reference trajectories for the original controllers: fixed points and the triangle of Exp. 1."""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np

from app.errors import ParamError


@dataclass(frozen=True)
class Reference:
    x_m: np.ndarray
    xd_m_s: np.ndarray
    xdd_m_s2: np.ndarray


@dataclass(frozen=True)
class FixedPoint:
    x_m: np.ndarray

    def at(self, t_s: float) -> Reference:
        return Reference(np.asarray(self.x_m, float), _Z3, _Z3)


_Z3 = np.zeros(3)
_Z3.setflags(write=False)


@dataclass(frozen=True)
class Polygon:
    """Closed polygon through ``vertices_m`` (V, 3), each edge in ``edge_time_s`` with quintic
    time scaling s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5: position, velocity and acceleration are
    continuous, the path stops at each corner (Experiment 1's triangle is the 3-vertex case)."""

    vertices_m: np.ndarray
    edge_time_s: float

    def __post_init__(self):
        V = np.array(self.vertices_m, dtype=float)
        if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] < 2 or not np.all(np.isfinite(V)):
            raise ParamError("vertices_m", f"need a (V >= 2, 3) finite array, got shape {V.shape}")
        if not (np.isfinite(self.edge_time_s) and self.edge_time_s > 0):
            raise ParamError("edge_time_s", f"must be > 0, got {self.edge_time_s!r}")
        object.__setattr__(self, "vertices_m", V)
        object.__setattr__(self, "_edges", np.roll(V, -1, axis=0) - V)

    def at(self, t_s: float) -> Reference:
        T = self.edge_time_s
        u = t_s / T
        f = math.floor(u)
        k = int(f) % self.vertices_m.shape[0]
        tau = u - f
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        sd = 30 * tau**2 * (1 - tau) ** 2 / T
        sdd = 60 * tau * (1 - tau) * (1 - 2 * tau) / T**2
        e = self._edges[k]
        return Reference(self.vertices_m[k] + s * e, sd * e, sdd * e)


def scaled_reference(trajectory, phase_s: float, speed_scale: float = 1.0) -> Reference:
    """The reference at ``phase_s`` of a trajectory whose phase advances at ``speed_scale``
    (d phase / dt, in [0, 1]; speed and separation monitoring slows the task this way): the
    velocity scales with it, the acceleration with its square (its rate of change neglected)."""
    ref = trajectory.at(phase_s)
    if speed_scale == 1.0:
        return ref
    return Reference(ref.x_m, speed_scale * ref.xd_m_s, speed_scale * speed_scale * ref.xdd_m_s2)


def triangle(centre_m, size_m: float = 0.2, edge_time_s: float = 1.5) -> Polygon:
    """An equilateral triangle in the vertical plane through ``centre_m`` facing +x."""
    c = np.asarray(centre_m, float)
    ang = np.deg2rad([90.0, 210.0, 330.0])
    verts = np.stack([c + size_m / np.sqrt(3) * np.array([0.0, np.cos(a), np.sin(a)]) for a in ang])
    return Polygon(verts, edge_time_s)
