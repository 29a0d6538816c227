r"""Commands the arm can execute: joint limits as a box on q̈, and prioritised saturation.

The arm is a double integrator driven at the tick period ``T`` (``q⁺ = q + q̇T + q̈T²/2``,
``q̇⁺ = q̇ + q̈T``; app.sim.integrator). A command keeps ``q⁺`` inside ``[q_min, q_max]``, ``|q̇⁺|``
inside ``v_max`` and ``|q̈|`` inside ``a_max`` — and keeps the joint able to stop before its
position limit — iff ``q̈`` lies in the per-joint box ``[lo, hi]`` with (Flacco, De Luca, Khatib,
*Control of Redundant Robots Under Hard Joint Constraints: Saturation in the Null Space*, IEEE
T-RO 31(3), 2015, eqs 17-19):

.. math::

    hi = \min\{\, a_{max},\ (v_{max} - \dot q)/T,\ 2(q_{max} - q - \dot q T)/T^2,
                  (\dot q^{+}_{max} - \dot q)/T \,\}

and ``lo`` symmetrically. The last term is the braking distance in the sampled loop: braking at
``a_max`` from ``q̇⁺`` (zero-order hold) covers exactly ``q̇⁺²/(2 a_max)`` (at multiples of
``a_max T``, less otherwise), so ``q⁺ + q̇⁺²/(2 a_max) <= q_max`` with ``q⁺ = q + T(q̇ + q̇⁺)/2`` gives

.. math:: \dot q^{+}_{max} = -\tfrac{a_{max}T}{2} + \sqrt{\tfrac{a_{max}^2T^2}{4} + 2a_{max}\,(q_{max} - q - \tfrac{T\dot q}{2})}

(the discrete-time form of Flacco et al.'s ``√(2 a_max (q_max − q))``). The condition is invariant:
from a state that meets it, full braking meets it again, so the box is never empty along a run.
A state that breaks it (an initial state, a limit tightened at run time) brakes: ``lo = hi =
clip(-q̇/T, -a_max, a_max)``.

Prioritised saturation. Every controller splits its command into an *avoidance* part and a
*task* part, ``q̈ = q̈_avoid + q̈_task`` (VIC: ``P̄ q̈_r`` and ``N̄ q̈_o`` of eq 22; TJ: the risk term
and the null-space task of eq 34; VL: the λ-terms of eq 35). The task is cut before the
avoidance, as in SNS's task scaling:

1. if ``q̈_avoid`` is inside the box, ``q̈ = q̈_avoid + s q̈_task`` with the largest ``s ∈ [0, 1]``
   that stays inside (``s = 1``: nothing was cut);
2. otherwise the task is dropped (``s = 0``) and the avoidance itself is scaled toward the box
   point nearest zero, ``c = clip(0, lo, hi)``: ``q̈ = c + t (q̈_avoid - c)`` with the largest
   ``t ∈ [0, 1]`` inside the box (``c`` always is).

``Saturation`` says what was cut, by how much, and which joint and which limit bound it. The
compiled twin is :func:`app.control._kernels.prioritised_saturation`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.control.safety import bound_acceleration
from app.errors import ParamError

#: which limit bound the scaling (index into BIND_NAMES; 0: nothing was cut)
BIND_NONE, BIND_ACCEL, BIND_SPEED, BIND_POSITION = 0, 1, 2, 3
BIND_NAMES = ("none", "acceleration", "speed", "position")


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits in the robot's joint order [rad, rad/s, rad/s²]."""

    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    v_max_rad_s: np.ndarray
    a_max_rad_s2: np.ndarray

    def __post_init__(self):
        arrs = [np.array(getattr(self, f), dtype=float) for f in ("q_min_rad", "q_max_rad", "v_max_rad_s", "a_max_rad_s2")]
        n = arrs[0].shape
        if any(a.shape != n or a.ndim != 1 or not np.all(np.isfinite(a)) for a in arrs):
            raise ParamError("limits", "need four finite joint vectors of the same length")
        if np.any(arrs[0] >= arrs[1]) or np.any(arrs[2] <= 0) or np.any(arrs[3] <= 0):
            raise ParamError("limits", "need q_min < q_max and positive speed and acceleration limits")
        for f, a in zip(("q_min_rad", "q_max_rad", "v_max_rad_s", "a_max_rad_s2"), arrs):
            a.setflags(write=False)
            object.__setattr__(self, f, a)

    @classmethod
    def of_robot(cls, robot) -> "JointLimits":
        """The DH file's limits (robot_description/ntu_arm.dh.toml)."""
        return cls(robot.q_min_rad, robot.q_max_rad, robot.v_max_rad_s, robot.a_max_rad_s2)

    def tighter(self, q_min_rad=None, q_max_rad=None, v_max_rad_s=None, a_max_rad_s2=None) -> "JointLimits":
        """Element-wise the tighter of these limits and the given ones (NaN entries: no limit
        there), e.g. a drives file's."""

        def pick(mine, other, fn):
            if other is None:
                return mine
            o = np.asarray(other, dtype=float)
            return np.where(np.isfinite(o), fn(mine, o), mine)

        return JointLimits(
            pick(self.q_min_rad, q_min_rad, np.maximum), pick(self.q_max_rad, q_max_rad, np.minimum),
            pick(self.v_max_rad_s, v_max_rad_s, np.minimum), pick(self.a_max_rad_s2, a_max_rad_s2, np.minimum),
        )

    def to_json(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("q_min_rad", "q_max_rad", "v_max_rad_s", "a_max_rad_s2")}


@dataclass(frozen=True)
class Saturation:
    """What prioritised saturation did at one tick."""

    task_scale: float  # s: the fraction of the task part kept (1: untouched)
    avoidance_scale: float  # t: the fraction of the avoidance part kept (1: untouched)
    joint: int  # the joint whose limit bound the scaling (-1: none)
    bound: str  # BIND_NAMES

    @property
    def cut(self) -> bool:
        return self.task_scale < 1.0 or self.avoidance_scale < 1.0

    def to_json(self, joint_names=None) -> dict:
        j = self.joint
        return {"task_scale": self.task_scale, "avoidance_scale": self.avoidance_scale, "bound": self.bound,
                "joint": (joint_names[j] if joint_names is not None and j >= 0 else (j if j >= 0 else None))}


NO_SATURATION = Saturation(1.0, 1.0, -1, "none")


def acceleration_box(q, qd, dt_s: float, limits: JointLimits):
    """``(lo, hi, bind_lo, bind_hi)``: the admissible q̈ per joint and which limit sets each side."""
    T = float(dt_s)
    A, V = limits.a_max_rad_s2, limits.v_max_rad_s
    room_hi = np.maximum(limits.q_max_rad - q, 0.0)
    room_lo = np.maximum(q - limits.q_min_rad, 0.0)
    h = 0.5 * A * T
    brake_hi = -h + np.sqrt(h * h + 2.0 * A * np.maximum(room_hi - 0.5 * T * qd, 0.0))  # max qd+ toward q_max
    brake_lo = -h + np.sqrt(h * h + 2.0 * A * np.maximum(room_lo + 0.5 * T * qd, 0.0))  # max -qd+ toward q_min
    cand_hi = np.stack([A, (V - qd) / T, 2.0 * (room_hi - qd * T) / T**2, (brake_hi - qd) / T])
    cand_lo = np.stack([-A, (-V - qd) / T, 2.0 * (-room_lo - qd * T) / T**2, (-brake_lo - qd) / T])
    kinds = np.array([BIND_ACCEL, BIND_SPEED, BIND_POSITION, BIND_POSITION])
    ih, il = np.argmin(cand_hi, axis=0), np.argmax(cand_lo, axis=0)
    hi, lo = cand_hi.min(axis=0), cand_lo.max(axis=0)
    empty = lo > hi
    brake = np.clip(-qd / T, -A, A)
    lo = np.where(empty, brake, lo)
    hi = np.where(empty, brake, hi)
    return lo, hi, kinds[il], kinds[ih]


def _largest_scale(base, step, lo, hi):
    """Largest s in [0, 1] with lo <= base + s step <= hi (base inside), and the binding joint."""
    s, j = 1.0, -1
    for i in range(base.shape[0]):
        if step[i] > 0.0:
            si = (hi[i] - base[i]) / step[i]
        elif step[i] < 0.0:
            si = (lo[i] - base[i]) / step[i]
        else:
            continue
        if si < s:
            s, j = max(si, 0.0), i
    return s, j


def prioritised_saturation(qdd_avoid, qdd_task, q, qd, dt_s: float, limits: JointLimits):
    """``(qdd, Saturation)``: the avoidance kept first, the task scaled into what is left."""
    lo, hi, bind_lo, bind_hi = acceleration_box(q, qd, dt_s, limits)
    tol = 1e-12 * (1.0 + np.abs(lo) + np.abs(hi))
    if np.all(qdd_avoid >= lo - tol) and np.all(qdd_avoid <= hi + tol):
        base = np.clip(qdd_avoid, lo, hi)
        s, j = _largest_scale(base, qdd_task, lo, hi)
        qdd = np.clip(base + s * qdd_task, lo, hi)
        if j < 0:
            return qdd, NO_SATURATION
        kind = bind_hi[j] if qdd_task[j] > 0 else bind_lo[j]
        return qdd, Saturation(float(s), 1.0, int(j), BIND_NAMES[kind])
    c = np.clip(0.0, lo, hi)
    t, j = _largest_scale(c, qdd_avoid - c, lo, hi)
    qdd = np.clip(c + t * (qdd_avoid - c), lo, hi)
    kind = BIND_NONE if j < 0 else (bind_hi[j] if qdd_avoid[j] > c[j] else bind_lo[j])
    return qdd, Saturation(0.0, float(t), int(j), BIND_NAMES[kind])


def bound_command(qdd_avoid, qdd_task, q, qd, dt_s: float, limits: JointLimits | None, a_max):
    """Every controller's output bound: ``(qdd, saturated, Saturation)``. With ``limits`` the
    prioritised saturation above; without, the whole command scaled uniformly into ``a_max``
    (the paper's simulations; ``a_max=None``: unbounded)."""
    if limits is not None:
        qdd, info = prioritised_saturation(qdd_avoid, qdd_task, q, qd, dt_s, limits)
        return qdd, info.cut, info
    qdd, sat = bound_acceleration(qdd_avoid + qdd_task, a_max)
    return qdd, sat, NO_SATURATION


def brake_command(q, qd, dt_s: float, limits: JointLimits) -> np.ndarray:
    """The safe hold inside the box: ``q̈ = -q̇/T`` (rest in one tick) scaled toward the box."""
    qdd, _ = prioritised_saturation(-np.asarray(qd, float) / dt_s, np.zeros_like(qd), q, qd, dt_s, limits)
    return qdd
