"""Deterministic kinematic simulation: the controller tick in closed loop with the double integrator
(the loop itself is app.sim.closed_loop's, the one the engine runs too).

Everything is a function of the initial state, the scripted obstacles, the parameters and dt, so
two runs with the same inputs give the same trajectory bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.control.regions import REGION_INDEX
from app.control.tick import ControlTick
from app.sim.closed_loop import ClosedLoop


@dataclass
class Trace:
    """Per-tick samples (every ``every`` ticks) of a simulation run."""

    t_s: list = field(default_factory=list)
    q: list = field(default_factory=list)
    qd: list = field(default_factory=list)
    qdd: list = field(default_factory=list)
    r_plus_norm: list = field(default_factory=list)
    region: list = field(default_factory=list)  # index into REGIONS
    sigma_min: list = field(default_factory=list)  # of J (NaN when k = 0)
    sigma_r_min: list = field(default_factory=list)  # of J_r (kinematic part), NaN when m = 0
    dphi_max: list = field(default_factory=list)  # max phi'(r_i) (the "Jacobian of phi")
    psi_min: list = field(default_factory=list)
    m: list = field(default_factory=list)
    min_obstacle_distance_m: list = field(default_factory=list)
    min_self_distance_m: list = field(default_factory=list)
    tracking_error_m: list = field(default_factory=list)
    x_m: list = field(default_factory=list)
    faults: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items() if k != "faults"}


class Simulation:
    def __init__(self, tick: ControlTick, obstacles, dt_s: float, q0, qd0=None, with_sigma_r: bool = False):
        self.tick = tick
        self.obstacles = obstacles
        self.dt_s = float(dt_s)
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros_like(self.q) if qd0 is None else np.array(qd0, dtype=float)
        self.t_s = 0.0
        self.k = 0
        self.with_sigma_r = with_sigma_r
        robot = tick.robot
        lim = tick.limits
        q_min, q_max = (robot.q_min_rad, robot.q_max_rad) if lim is None else (lim.q_min_rad, lim.q_max_rad)
        self._loop = ClosedLoop(tick, self.dt_s, q_min, q_max)

    def step(self):
        st = self._loop.step(self.q, self.qd, self.obstacles(self.t_s), self.t_s, 1.0)  # the task on sim time
        self.q, self.qd = st.q, st.qd
        self.k += 1
        self.t_s = self.k * self.dt_s
        return st.res

    def run(self, duration_s: float, every: int = 1) -> Trace:
        tr = Trace()
        n_steps = int(round(duration_s / self.dt_s))
        for i in range(n_steps):
            t, q, qd = self.t_s, self.q, self.qd
            res = self.step()
            if i % every:
                continue
            risk, out = res.risk, res.out
            tr.t_s.append(t)
            tr.q.append(q)
            tr.qd.append(qd)
            tr.qdd.append(res.qdd_rad_s2)
            tr.region.append(REGION_INDEX[out.region])
            tr.sigma_min.append(out.sigma_min)
            tr.psi_min.append(float(out.psi.min()) if out.psi.size else 1.0)
            if out.fault:
                tr.faults.append((t, out.fault))
            if risk is None:
                for lst in (tr.r_plus_norm, tr.min_obstacle_distance_m, tr.min_self_distance_m, tr.tracking_error_m,
                            tr.sigma_r_min, tr.dphi_max):
                    lst.append(np.nan)
                tr.m.append(0)
                tr.x_m.append(np.full(3, np.nan))
                continue
            tr.r_plus_norm.append(risk.r_plus_norm)
            tr.m.append(risk.m)
            tr.min_obstacle_distance_m.append(risk.min_obstacle_distance_m)
            tr.min_self_distance_m.append(risk.min_self_distance_m)
            tr.tracking_error_m.append(res.task.tracking_error_m)
            tr.x_m.append(res.task.x_m)
            tr.dphi_max.append(float(risk.dphi.max()) if risk.m else 0.0)
            if self.with_sigma_r and risk.m:
                tr.sigma_r_min.append(float(np.linalg.svd(risk.J_r, compute_uv=False).min()))
            else:
                tr.sigma_r_min.append(np.nan)
        return tr
