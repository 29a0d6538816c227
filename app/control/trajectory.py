"""Reference trajectories for the original controllers: fixed points, the triangle of Exp. 1, and
the lead-in that starts a reference where the tool is (:class:`LeadIn`).

Every edge of a :class:`Polygon` runs on a quintic time scaling, so the reference's velocity and
acceleration are continuous and zero at the corners: a reference with velocity jumps at the
corners (constant speed per edge) cannot be followed by an arm with bounded q̈ and costs ~16 mm
RMS at K_x = 10 (measured: 9 s from home, 1 kHz, nobody near). The Cartesian impedance (32) feeds the
reference's velocity and acceleration forward, which is what keeps the error near a millimetre or below
with nobody near (1.2 mm at K_x = 10, 0.03 mm at 50; without the feed-forward: 72 mm RMS; velocity only: 20 mm).
"""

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


@dataclass(frozen=True)
class LeadIn:
    """``trajectory`` starting at ``x_start_m``: the offset between ``x_start_m`` and the
    trajectory's start is blended out with the quintic ``w(tau) = 1 - (10 tau^3 - 15 tau^4 +
    6 tau^5)``, ``tau = t / lead_s``:

        x_r(t) = x_t(t) + w(t) (x_start - x_t(0)),   for 0 <= t < lead_s;  x_r(t) = x_t(t) after,

    with ``xd_r``, ``xdd_r`` its exact derivatives. ``w`` goes from 1 to 0 with zero first and
    second derivatives at both ends, so the reference starts at ``x_start_m`` with the
    trajectory's own velocity and acceleration (zero for a polygon), is C2 everywhere and equals
    the trajectory from ``lead_s`` on, on the trajectory's own clock: anything timed against the
    trajectory (a motion following the nominal tool path) stays in step.

    Why: the triangle of Exp. 1 is centred on the home tool point, so its first vertex is 11.5 cm
    from where the tool starts. Handed to the impedance as a step, that offset alone is 24 mm of
    the RMS tracking error over a 9 s run at K_x = 10 (1.2 mm without it) and asks for a burst of
    joint acceleration at t = 0 (the acceleration box's limit at K_x = 400). The peak extra
    acceleration of the blend is ``5.77 |offset| / lead_s^2`` (0.30 m/s^2 for 11.5 cm in 1.5 s)."""

    trajectory: object  # .at(t) -> Reference
    x_start_m: np.ndarray
    lead_s: float

    def __post_init__(self):
        x = np.array(self.x_start_m, dtype=float)
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ParamError("x_start_m", f"need a finite 3-vector, got {self.x_start_m!r}")
        if not (isinstance(self.lead_s, (int, float)) and np.isfinite(self.lead_s) and self.lead_s > 0):
            raise ParamError("lead_s", f"must be a finite number > 0, got {self.lead_s!r}")
        object.__setattr__(self, "x_start_m", x)
        object.__setattr__(self, "_offset", x - self.trajectory.at(0.0).x_m)

    def at(self, t_s: float) -> Reference:
        ref = self.trajectory.at(t_s)
        T = self.lead_s
        if t_s >= T:
            return ref
        tau = max(t_s, 0.0) / T
        w = 1.0 - tau**3 * (10 - 15 * tau + 6 * tau**2)
        wd = -30 * tau**2 * (1 - tau) ** 2 / T
        wdd = -60 * tau * (1 - tau) * (1 - 2 * tau) / T**2
        o = self._offset
        return Reference(ref.x_m + w * o, ref.xd_m_s + wd * o, ref.xdd_m_s2 + wdd * o)


def triangle(centre_m, size_m: float = 0.2, edge_time_s: float = 1.5) -> Polygon:
    """An equilateral triangle in the vertical plane through ``centre_m`` facing +x."""
    c = np.asarray(centre_m, float)
    ang = np.deg2rad([90.0, 210.0, 330.0])
    verts = np.stack([c + size_m / np.sqrt(3) * np.array([0.0, np.cos(a), np.sin(a)]) for a in ang])
    return Polygon(verts, edge_time_s)
