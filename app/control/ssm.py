r"""Speed and separation monitoring (ISO/TS 15066:2016, §5.5.4) on top of the avoidance law.

The protective separation distance between a person and the robot (clause 5.5.4.2.3, eq 1),

.. math::

    S_p(t_0) = S_h + S_r + S_s + C + Z_d + Z_r,

with ``S_h = v_h (T_r + T_s)`` the person's travel while the robot reacts and stops, ``S_r = v_r
T_r`` the robot's travel during its reaction time, ``S_s`` its stopping distance, ``C`` the
intrusion distance (ISO 13855) and ``Z_d, Z_r`` the position uncertainties of the sensor and the
robot. Here it is evaluated for every bone × link pair from the capsules themselves (so
``d`` is the surface distance of the two capsules and ``C = 0``: the limb *is* the capsule):

* ``v_h``: the bone's filtered speed, max over its two end points (or 1.6 m/s, ISO 13855's
  walking speed, with ``human_speed = "iso"``);
* ``v_r``: the speed of the robot capsule, max over its end points (``v = v_lin + ω × x``);
* ``T_s``: the arm's stopping time at its limits, ``max_i |q̇_i| / a_max,i`` — the safe hold
  (app.control.limits.brake_command) brakes all joints together, so ``S_s = v_r T_s / 2``;
* ``T_r``: the reaction time (sensor frame + filter + loop; ``reaction_s``, 0.1 s);
* ``C + Z_d + Z_r``: ``uncertainty_m`` (0.05 m: Kinect joint noise and latency).

The margin ``d - S_p`` (min over pairs) is published as ``ssm_margin_m``. The *task's* speed is
scaled by ``ssm_scale = clip(margin / band_m, 0, 1)`` (the reference trajectory's phase advances
at that rate; app.control.trajectory.scaled_reference), so as a person closes in the task slows
and, at ``S_p``, stops — the protective stop of §5.5.4 — while the avoidance (which is not
scaled) keeps the arm away with the headroom the slower task left it. The compiled twin is
:func:`app.control._kernels.ssm_margin`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app import ranges
from app.errors import ParamError

ISO_HUMAN_SPEED_M_S = 1.6  # ISO 13855 walking speed, ISO/TS 15066 §5.5.4.2.3 when v_h is not measured
HUMAN_SPEEDS = ("measured", "iso")


@dataclass(frozen=True)
class SSMParams:
    reaction_s: float = 0.1  # T_r
    uncertainty_m: float = 0.05  # C + Z_d + Z_r
    band_m: float = 0.15  # margin over which the task speed goes from 1 to 0
    human_speed: str = "measured"

    def __post_init__(self):
        ranges.check(self, ("reaction_s", "uncertainty_m", "band_m"), prefix="ssm_")  # app.ranges.RANGES
        if self.human_speed not in HUMAN_SPEEDS:
            raise ParamError("ssm_human_speed", f"must be one of {', '.join(HUMAN_SPEEDS)}, got {self.human_speed!r}")


@dataclass(frozen=True)
class SSMState:
    margin_m: float  # min over bone x link pairs of d - S_p (inf: nobody)
    scale: float  # the task speed scale in [0, 1]
    pair: int  # the pair setting the margin (-1: none)


def stopping_time_s(qd, a_max) -> float:
    """``T_s``: all joints braked together at their limits stop after ``max_i |q̇_i| / a_max,i``."""
    return float(np.max(np.abs(qd) / a_max)) if qd.size else 0.0


def ssm_margin(kin, robot, obstacles, d_cart_m, tab, a_max, params: SSMParams) -> SSMState:
    """The numpy oracle: per obstacle pair ``d - S_p`` (ISO/TS 15066 eq 1), the min, the scale."""
    P = tab.n_obstacle_pairs
    if P == 0:
        return SSMState(float("inf"), 1.0, -1)
    caps = robot.capsules
    L = caps.link
    R, p, V = kin.R_world_link, kin.p_world_link, kin.V_world_link
    xa = np.einsum("cij,cj->ci", R[L], caps.a_link_m) + p[L]
    xb = np.einsum("cij,cj->ci", R[L], caps.b_link_m) + p[L]
    va = V[L, :3] + np.cross(V[L, 3:], xa)
    vb = V[L, :3] + np.cross(V[L, 3:], xb)
    v_r = np.maximum(np.linalg.norm(va, axis=1), np.linalg.norm(vb, axis=1))
    if params.human_speed == "iso":
        v_h = np.full(obstacles.count, ISO_HUMAN_SPEED_M_S)
    else:
        v_h = np.maximum(np.linalg.norm(obstacles.va_m_s, axis=1), np.linalg.norm(obstacles.vb_m_s, axis=1))
    T_s = stopping_time_s(kin.qd, a_max)
    T_r = params.reaction_s
    vr = v_r[tab.ia[:P]]
    vh = v_h[tab.obstacle_index[:P]]
    S_p = vh * (T_r + T_s) + vr * T_r + 0.5 * vr * T_s + params.uncertainty_m
    margin = d_cart_m[:P] - S_p
    i = int(np.argmin(margin))
    mg = float(margin[i])
    return SSMState(mg, float(np.clip(mg / params.band_m, 0.0, 1.0)), i)
