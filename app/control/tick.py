"""One controller tick: a pure function of (state, obstacles, params, task).

    q, qd -> kinematics -> risk space (eqs 2-11) -> original controller qdd_o -> law (14-22) -> qdd_d
          -> prioritised saturation into the joint-limit box (app.control.limits)
          -> speed and separation monitoring (ISO/TS 15066 §5.5.4, app.control.ssm): the task's
             speed scale for the next tick

No I/O, no locks. Non-finite input (state or obstacles) or a non-finite result never leaves the
tick: it answers with the safe hold (bounded braking, app.control.safety) and names the fault.
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from app.backend import Backend, require
from app.control._kernels import FusedTick, fused_vic_tick
from app.control.impedance import ControlOutput, VirtualImpedance, saturation_of
from app.control.limits import JointLimits, brake_command
from app.control.ssm import ISO_HUMAN_SPEED_M_S, SSMParams, SSMState, ssm_margin
from app.control.regions import REGIONS
from app.control.tasks import TaskTerms, orientation_weight
from app.control.trajectory import FixedPoint
from app.control.safety import hold_command
from app.errors import NonFiniteError
from app.geometry.capsules import ObstacleCapsules
from app.risk._kernels import RiskRows
from app.risk.shaping import PHI_CODES, PSI_CODES
from app.risk.space import MIN_CENTRE_DIST_M, RiskParams, RiskSpace, RiskState, check_state_finite
from app.robot.model import ToolState


class TickResult:
    """What one tick produced: ``qdd_rad_s2`` and ``region`` always; ``out``, ``risk`` (None when
    the tick faulted before the risk space), ``task`` and ``tool`` are built on first access on
    the fused path (the loop reads them only when it publishes a snapshot)."""

    __slots__ = ("qdd_rad_s2", "region", "ssm", "saturated", "_out", "_risk", "_task", "_tool", "_raw")

    def __init__(self, qdd, out=None, risk=None, task=None, tool=None, region=None, raw=None, ssm=None, saturated=None):
        self.qdd_rad_s2 = qdd
        self.region = out.region if out is not None else region
        self.ssm: SSMState = ssm if ssm is not None else _NO_SSM  # speed and separation monitoring
        self.saturated = bool(out.saturated) if saturated is None else bool(saturated)  # the output bound cut it
        self._out, self._risk, self._task, self._tool, self._raw = out, risk, task, tool, raw

    def _build(self):
        raw, self._raw = self._raw, None
        if raw is None:
            return
        f, ref, t_s = raw  # f: FusedTick
        self._risk = RiskState.of_rows(RiskRows._make(f.risk))
        self._tool = ToolState(*f.tool)
        x = self._tool.x_m
        if ref is None:
            ref, err = FixedPoint(x).at(t_s), 0.0
        else:
            e = x - ref.x_m
            err = float(np.sqrt(e @ e))
        self._task = TaskTerms(f.qdd_o, x, f.xd, ref, self._tool.J_x[:3], err)
        self._out = ControlOutput(f.qdd, REGIONS[f.region], f.sigma, f.psi, f.b_f, f.saturated,
                                  saturation=saturation_of(f.satinfo))

    @property
    def fault(self) -> str | None:
        """Why the safe hold replaced the law (None on the fused path, which has no fault)."""
        return None if self._raw is not None else self._out.fault

    def summary(self) -> tuple[float, float, float, float]:
        """``(min obstacle distance, min self distance, ||r_+||, tracking error)`` without building
        the full objects (the loop calls this every tick for the report)."""
        if self._raw is not None:
            f, ref, _ = self._raw
            rk = f.risk
            rp = rk[_RISK_R_PLUS]
            err = 0.0
            if ref is not None:
                e = f.tool[_TOOL_X] - ref.x_m
                err = float(np.sqrt(e @ e))
            return float(rk[_RISK_MIN_OBS]), float(rk[_RISK_MIN_SELF]), float(np.sqrt(rp @ rp)), err
        risk = self._risk
        if risk is None:
            return float("nan"), float("nan"), float("nan"), float("nan")
        return risk.min_obstacle_distance_m, risk.min_self_distance_m, risk.r_plus_norm, self._task.tracking_error_m

    @property
    def out(self) -> ControlOutput:
        if self._raw is not None:
            self._build()
        return self._out

    @property
    def risk(self) -> RiskState | None:
        if self._raw is not None:
            self._build()
        return self._risk

    @property
    def task(self):
        if self._raw is not None:
            self._build()
        return self._task

    @property
    def tool(self):
        if self._raw is not None:
            self._build()
        return self._tool


class ControlTick:
    """``tick(q, qd, obstacles, t_s, dt_s, speed_scale=1) -> TickResult``.

    ``limits`` (:class:`~app.control.limits.JointLimits`): every command stays in the joint-limit
    box, the task cut before the avoidance (the engine's mode). Without it, ``a_max`` bounds the
    acceleration uniformly (the paper's simulations). ``ssm`` (:class:`SSMParams`, needs
    ``limits``): the result carries the ISO/TS 15066 margin and the task speed scale. ``t_s`` is
    the task's phase (the engine advances it by ``speed_scale dt`` per tick).

    ``backend`` (:class:`app.backend.Backend`) chooses every part's implementation, once: NUMBA
    (the fused compiled tick where it applies, else the compiled risk space and law), NUMPY (the
    oracles: numpy risk space, ``compute_numpy`` of the law, ``terms_numpy`` of the task) or COAL
    (NUMPY with coal's distances)."""

    def __init__(self, robot, controller, task, risk_params: RiskParams | None = None, a_max="robot",
                 limits: JointLimits | None = None, ssm: SSMParams | None = None, backend: Backend = Backend.NUMBA):
        self.robot = robot
        self.backend = require(backend)
        self.risk_space = RiskSpace(robot, self.backend)
        self.controller = controller
        self.task = task
        self.risk_params = risk_params or RiskParams()
        self.limits = limits
        self.ssm = ssm if limits is not None else None
        self._ssm_kernel_args = _ssm_args(self.ssm) if self.ssm is not None else _NO_SSM_ARGS  # once, not per tick
        if limits is not None:
            a_max = limits.a_max_rad_s2
        self.a_max = robot.a_max_rad_s2 if isinstance(a_max, str) else a_max
        self._checked_obstacles = None
        if hasattr(controller, "a_max"):
            controller.a_max = self.a_max
        if hasattr(controller, "limits"):
            controller.limits = limits
        self._law_sees_obstacles = bool(getattr(controller, "uses_obstacles", False))  # the CBF filter's barrier rows

    @property
    def fused(self) -> bool:
        """True when the whole tick runs as one compiled call (VIC, the NUMBA backend, a kernel task)."""
        return (
            self.backend is Backend.NUMBA and isinstance(self.controller, VirtualImpedance)
            and hasattr(self.task, "kernel_args")
        )

    def __call__(self, q, qd, obstacles: ObstacleCapsules, t_s: float, dt_s: float, speed_scale: float = 1.0) -> TickResult:
        try:
            check_state_finite(q, qd)
            if obstacles is not self._checked_obstacles:  # obstacle sets change at sensor rate, not per tick
                obstacles.check_finite()
                self._checked_obstacles = obstacles
            if self.fused:
                return self._fused(q, qd, obstacles, t_s, dt_s, speed_scale)
            kin = self.robot.kinematics(q, qd)
            risk = self.risk_space.evaluate(kin, obstacles, self.risk_params)
            compiled = self.backend is Backend.NUMBA
            tool = self.robot.tool(kin) if compiled else self.robot.tool_numpy(kin)
            terms = self.task.terms if compiled else getattr(self.task, "terms_numpy", self.task.terms)
            task = terms(self.robot, kin, tool, t_s, orientation_weight(risk), speed_scale)
            law = self.controller.compute if compiled else getattr(self.controller, "compute_numpy", self.controller.compute)
            out = law(risk, kin, task, dt_s, obstacles) if self._law_sees_obstacles else law(risk, kin, task, dt_s)
            if not np.isfinite(out.qdd_rad_s2 @ out.qdd_rad_s2):
                raise NonFiniteError("controller produced a non-finite acceleration")
            ssm = None
            if self.ssm is not None:
                ssm = ssm_margin(kin, self.robot, obstacles, risk.d_cart_m, self.risk_space.table(obstacles.count),
                                 self.limits.a_max_rad_s2, self.ssm)
            return TickResult(out.qdd_rad_s2, out, risk, task, tool, ssm=ssm)
        except NonFiniteError as exc:
            return self._hold(q, qd, dt_s, str(exc))

    def _hold(self, q, qd, dt_s: float, why: str) -> TickResult:
        qdd = self.brake(q, qd, dt_s)
        z = np.zeros(0)
        return TickResult(qdd, ControlOutput(qdd, "S_o", z, z, 1.0, True, fault=why), None, None, None,
                          ssm=_HOLD_SSM if self.ssm is not None else None)

    def brake(self, q, qd, dt_s: float) -> np.ndarray:
        """The bounded stop (faults, stale tracking): inside the joint-limit box when limits are
        set, else ``-qd/dt`` scaled into a_max."""
        if self.limits is not None and np.all(np.isfinite(q)) and np.all(np.isfinite(qd)):
            return brake_command(q, qd, dt_s, self.limits)
        return hold_command(qd, self.a_max, dt_s)

    def _fused(self, q, qd, obstacles: ObstacleCapsules, t_s: float, dt_s: float, speed_scale: float) -> TickResult:
        robot, caps, rp, p = self.robot, self.robot.capsules, self.risk_params, self.controller.params
        tab = self.risk_space.table(obstacles.count)
        code, gains, q_ref, ref = self.task.kernel_args(t_s, speed_scale)
        z3 = _Z3
        use = self.a_max is not None
        lim, ssm = self.limits, self.ssm
        box = lim is not None
        H, J, dJ = robot.pinocchio_terms(q, qd)
        f = FusedTick._make(fused_vic_tick(
            H, J, dJ, q, qd, robot.p_last_tool_m, robot.R_last_tool,
            caps.link, caps.a_link_m, caps.b_link_m, caps.radius_m, self.risk_space._support,
            obstacles.a_m, obstacles.b_m, obstacles.radius_m,
            obstacles.va_m_s, obstacles.vb_m_s, obstacles.aa_m_s2, obstacles.ab_m_s2,
            tab.ia, tab.ib, tab.link_a, tab.link_b, tab.obstacle_index, tab.n_obstacle_pairs, tab.movable,
            robot.q_min_rad, robot.q_max_rad, float(rp.dbar_C_m), float(rp.dbar_self_m), float(rp.dbar_J_rad),
            PHI_CODES[rp.phi], bool(rp.obstacle_velocity), MIN_CENTRE_DIST_M,
            code, gains, q if q_ref is None else q_ref,
            z3 if ref is None else ref.x_m, z3 if ref is None else ref.xd_m_s, z3 if ref is None else ref.xdd_m_s2,
            float(p.k_r), float(p.b_r), float(p.sigma_thre), PSI_CODES[p.psi], float(p.qd_thre_rad_s), float(dt_s),
            self.a_max if use else _NO_LIMIT, use,
            lim.q_min_rad if box else _NO_LIMIT, lim.q_max_rad if box else _NO_LIMIT,
            lim.v_max_rad_s if box else _NO_LIMIT, lim.a_max_rad_s2 if box else _NO_LIMIT, box,
            ssm is not None, *self._ssm_kernel_args,
        ))
        qdd = f.qdd
        if not np.isfinite(qdd @ qdd):
            return self._hold(q, qd, dt_s, "controller produced a non-finite acceleration")
        return TickResult(qdd, region=REGIONS[f.region], raw=(f, ref, t_s),
                          ssm=SSMState(*f.ssm) if ssm is not None else None, saturated=f.saturated)


def _ssm_args(ssm: SSMParams) -> tuple:
    return (float(ssm.reaction_s), float(ssm.uncertainty_m), float(ssm.band_m),
            ISO_HUMAN_SPEED_M_S if ssm.human_speed == "iso" else 0.0)


_NO_SSM_ARGS = (0.0, 0.0, 1.0, 0.0)
# fields the loop reads every tick from the fused tick's plain tuples, by name (no NamedTuple per tick)
_RISK_R_PLUS = RiskRows._fields.index("r_plus")
_RISK_MIN_OBS = RiskRows._fields.index("min_obstacle_distance_m")
_RISK_MIN_SELF = RiskRows._fields.index("min_self_distance_m")
_TOOL_X = [f.name for f in fields(ToolState)].index("x_m")
_NO_SSM = SSMState(float("inf"), 1.0, -1)
_HOLD_SSM = SSMState(float("inf"), 0.0, -1)  # a fault holds the task too
_Z3 = np.zeros(3)
_NO_LIMIT = np.ones(0)
