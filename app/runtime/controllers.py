"""The controller factory: the tick the engine runs, built from the parameters.

A parameter change rebuilds only what it touches: the task (task, K_x, B_x, K_q, B_q), the
controller (controller, the law's gains), the risk parameters or the SSM settings; the tick's
risk space (its pair tables and warm caches) is kept across every change.
"""

from __future__ import annotations

import numpy as np

from app.control.baselines import TransposeJacobian, VelocityLevel
from app.control.cbf import CBFFilter
from app.control.impedance import VirtualImpedance
from app.control.tasks import CartesianImpedance, JointImpedance
from app.control.tick import ControlTick
from app.control.trajectory import LeadIn, triangle
from app.runtime import params as P

TASK_KEYS = ("task", "K_x", "B_x", "K_q", "B_q", "task_lead_in_s", "W_ori", "K_null")
CONTROLLER_KEYS = ("controller", "k_r", "b_r", "sigma_thre", "psi", "qd_thre_rad_s", "K_x", "B_x",
                   "cbf_alpha", "cbf_margin_m", "cbf_K", "cbf_rate_hz", "task")  # cbf: the task chooses its QP's tasks


def _key(p: dict, names) -> tuple:
    return tuple(p[n] for n in names)


class ControllerFactory:
    def __init__(self, robot, home_q, limits):
        self.robot, self.home_q, self.limits = robot, home_q, limits
        self._task_key = self._ctrl_key = None
        self._task = self._ctrl = None
        self._tick: ControlTick | None = None

    def tick_for(self, p: dict) -> ControlTick:
        """The tick for parameters ``p`` (the same object, updated, when only some parts changed)."""
        if _key(p, TASK_KEYS) != self._task_key:
            self._task, self._task_key = self._make_task(p), _key(p, TASK_KEYS)
        if _key(p, CONTROLLER_KEYS) != self._ctrl_key:
            self._ctrl, self._ctrl_key = self._make_controller(p), _key(p, CONTROLLER_KEYS)
        old = self._tick
        tick = ControlTick(self.robot, self._ctrl, self._task, P.risk_params(p), limits=self.limits, ssm=P.ssm_params(p))
        if old is not None:  # keep the pair tables (and warm caches) across rebuilds
            tick.risk_space = old.risk_space
        self._tick = tick
        return tick

    def _make_task(self, p):
        robot = self.robot
        if p["task"] == "triangle":
            x0 = robot.tool(robot.kinematics(self.home_q, np.zeros(robot.n))).x_m
            ref = triangle(x0, size_m=0.2, edge_time_s=1.5)
            if p["task_lead_in_s"] > 0:  # start the reference at the tool, not 11.5 cm away on the first vertex
                ref = LeadIn(ref, x0, p["task_lead_in_s"])
            return CartesianImpedance(ref, K_x=p["K_x"], B_x=p["B_x"], W_ori=p["W_ori"], K_null=p["K_null"],
                                      q_posture_rad=self.home_q)
        return JointImpedance(self.home_q, K_q=p["K_q"], B_q=p["B_q"])

    def _make_controller(self, p):
        if p["controller"] == "cbf":
            return CBFFilter(self.robot, P.cbf_params(p), self.home_q, track_tool=p["task"] == "triangle")
        if p["controller"] == "vic":
            return VirtualImpedance(P.vic_params(p))
        if p["controller"] == "tj":
            return TransposeJacobian(k_r=p["k_r"], b_r=p["b_r"], K_x=p["K_x"], B_x=p["B_x"])
        return VelocityLevel(K_x=p["K_x"])
