"""The closed loop of one tick, shared by the engine and the paper's simulations:

    (q, q̇) ─▶ controller tick (or the braking hold) ─▶ q̈ ─▶ integrator ─▶ (q⁺, q̇⁺) ─▶ report

Pure: a function of the state handed in (q, q̇, the task's phase and speed scale), the obstacles
and the tick's configuration; it keeps no state but the report it accumulates into. The task's
phase advances at the speed scale the tick ran at; the next tick runs at the scale this one's
speed and separation monitoring produced (app.control.ssm). Braking (stale tracking) holds the
phase. Hard joint stops in the integrator are the last line: the joint-limit box (app.control.
limits) normally keeps the arm off them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from app.control.regions import REGION_INDEX
from app.sim._kernels import closed_loop_tail
from app.sim.report import ReportAccumulator


class Step(NamedTuple):
    """What one closed-loop tick produced (a NamedTuple: built every tick, ~4x cheaper than a
    frozen dataclass)."""

    q: np.ndarray  # after the tick
    qd: np.ndarray
    qdd: np.ndarray  # the command held over the tick
    res: object  # the TickResult (None while braking)
    phase_s: float  # the task's phase for the next tick
    speed_scale: float  # the task's speed scale for the next tick


class ClosedLoop:
    """``step`` runs the controller tick (one compiled call on the fused path), then the integrator
    and the report's measures of the command in one more (app.sim._kernels.closed_loop_tail); what
    is left in Python is the bookkeeping of a few scalars."""

    def __init__(self, tick, dt_s: float, q_min, q_max, report: ReportAccumulator | None = None):
        self.tick = tick
        self.dt_s = float(dt_s)
        self.q_min, self.q_max = q_min, q_max
        self.report = report

    def step(self, q, qd, obstacles, phase_s: float, speed_scale: float, braking: bool = False) -> Step:
        dt = self.dt_s
        if braking:
            qdd = self.tick.brake(q, qd, dt)
            res = None
        else:
            res = self.tick(q, qd, obstacles, phase_s, dt, speed_scale)
            qdd = res.qdd_rad_s2
        acc = self.report
        limits = self.q_min is not None
        inv_v = _NONE if acc is None or acc.inv_v_max is None else acc.inv_v_max
        inv_a = _NONE if acc is None or acc.inv_a_max is None else acc.inv_a_max
        q1, qd1, speed, accel, speed_ratio, accel_ratio = closed_loop_tail(
            q, qd, qdd, dt, self.q_min if limits else _NONE, self.q_max if limits else _NONE, limits, inv_v, inv_a)
        dbar = self.tick.risk_params.dbar_C_m
        if res is not None:
            ssm = res.ssm
            next_phase, next_scale = phase_s + speed_scale * dt, ssm.scale
            if acc is not None:
                summary = res.summary()
                acc.add_measured(REGION_INDEX[res.region], summary, speed, accel, res.fault is not None)
                acc.add_safety_measured(speed_ratio, accel_ratio, summary[0], dbar, ssm.margin_m, res.saturated)
        else:
            next_phase, next_scale = phase_s, 0.0  # braking: the task holds its phase
            if acc is not None:
                acc.add_measured(0, _BRAKING_SUMMARY, speed, accel, True)
                acc.add_safety_measured(speed_ratio, accel_ratio, np.inf, dbar, np.inf, False)
        return Step(q1, qd1, qdd, res, next_phase, next_scale)


_NONE = np.zeros(0)
_BRAKING_SUMMARY = (np.inf, np.inf, 0.0, float("nan"))
