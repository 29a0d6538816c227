"""One controller tick: a pure function of (state, obstacles, params, task).

    q, qd -> kinematics -> risk space (eqs 2-11) -> original controller qdd_o -> law (14-22) -> qdd_d
          -> prioritised saturation into the joint-limit box (app.control.limits)
          -> speed and separation monitoring (ISO/TS 15066 §5.5.4, app.control.ssm): the task's
             speed scale for the next tick

No I/O, no locks. Non-finite input (state or obstacles) or a non-finite result never leaves the
tick: it answers with the safe hold (bounded braking, app.control.safety) and names the fault.
"""

from __future__ import annotations

import numpy as np

from app.backend import Backend, require
from app.control.fused._kernels import FAULT_NONE, FAULT_STATE, FusedTick, FusedWorkspace, fused_vic_tick
from app.control.impedance import ControlOutput, VirtualImpedance, saturation_of
from app.control.limits import JointLimits, brake_command
from app.control.ssm import ISO_HUMAN_SPEED_M_S, SSMParams, SSMState, ssm_margin
from app.control.regions import REGIONS
from app.control.tasks import TaskTerms, orientation_weight
from app.control.trajectory import FixedPoint
from app.control.safety import hold_command
from app.errors import NonFiniteError
from app.geometry.capsules import ObstacleCapsules
from app.risk.shaping import PHI_CODES, PSI_CODES
from app.risk.space import MIN_CENTRE_DIST_M, RiskParams, RiskSpace, RiskState, check_state_finite
from app.robot.model import ToolState


class TickResult:
    """What one tick produced: ``qdd_rad_s2`` and ``region`` always; ``out``, ``risk`` (None when
    the tick faulted before the risk space), ``task`` and ``tool`` are built on first access on
    the fused path (the loop reads them only when it publishes a snapshot).

    On the fused path they are read from the ControlTick's workspace, which the next tick
    overwrites: read them before the next tick, or :meth:`detach` the result first (the loop
    does, before handing a result to another thread). Reading a result the workspace has moved
    past raises (it never shows another tick's numbers)."""

    __slots__ = ("qdd_rad_s2", "region", "ssm", "saturated", "_out", "_risk", "_task", "_tool", "_raw")

    def __init__(self, qdd, out=None, risk=None, task=None, tool=None, region=None, raw=None, ssm=None, saturated=None):
        self.qdd_rad_s2 = qdd
        self.region = out.region if out is not None else region
        self.ssm: SSMState = ssm if ssm is not None else _NO_SSM  # speed and separation monitoring
        self.saturated = bool(out.saturated) if saturated is None else bool(saturated)  # the output bound cut it
        self._out, self._risk, self._task, self._tool, self._raw = out, risk, task, tool, raw

    def detach(self) -> "TickResult":
        """Keep this tick's numbers past the next tick (a copy of the workspace's two buffers)."""
        raw = self._raw
        if raw is not None:
            f, ref, t_s, ws, serial = raw
            self._check(ws, serial)
            self._raw = (f, ref, t_s, ws.copy(), serial)
        return self

    @staticmethod
    def _check(ws, serial):
        if ws.serial != serial:
            raise RuntimeError("this TickResult's workspace holds a later tick: detach() it before the next tick")

    def _build(self):
        raw = self._raw
        if raw is None:
            return
        f, ref, t_s, ws, serial = raw  # f: FusedTick
        self._check(ws, serial)
        v = ws.views()
        m, k = f.m, f.k
        self._risk = RiskState(
            *(v[name][:m].copy() for name in _ROW_FIELDS), v["d_cart_m"].copy(), v["d_joint_rad"].copy(),
            float(f.min_obstacle_distance_m), float(f.min_self_distance_m), v["closest_grad_d"].copy(),
            float(f.closest_distance_m))
        self._tool = ToolState(*(v[name].copy() for name in _TOOL_FIELDS))
        x = self._tool.x_m
        if ref is None:
            ref = FixedPoint(x).at(t_s)
        self._task = TaskTerms(v["qdd_o"].copy(), x, v["xd"].copy(), ref, self._tool.J_x[:3], float(f.tracking_error_m))
        self._out = ControlOutput(self.qdd_rad_s2, REGIONS[f.region], v["sigma"][:k].copy(), v["psi"][:k].copy(),
                                  float(f.b_f), bool(f.saturated), saturation=saturation_of(v["satinfo"].copy()))
        self._raw = None

    @property
    def fault(self) -> str | None:
        """Why the safe hold replaced the law (None on the fused path, which has no fault)."""
        return None if self._raw is not None else self._out.fault

    def summary(self) -> tuple[float, float, float, float]:
        """``(min obstacle distance, min self distance, ||r_+||, tracking error)`` without building
        the full objects (the loop calls this every tick for the report)."""
        if self._raw is not None:
            f = self._raw[0]
            return f.min_obstacle_distance_m, f.min_self_distance_m, f.r_plus_norm, f.tracking_error_m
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
        self._fused_cache: dict = {}  # obstacle count -> (FusedWorkspace, fixed kernel arguments)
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
            if obstacles is not self._checked_obstacles:  # obstacle sets change at sensor rate, not per tick
                obstacles.check_finite()
                self._checked_obstacles = obstacles
            if self.fused:  # the kernel checks the state itself
                return self._fused(q, qd, obstacles, t_s, dt_s, speed_scale)
            check_state_finite(q, qd)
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
        ws, static = self._fused_setup(obstacles.count)
        code, gains, q_ref, ref = self.task.kernel_args(t_s, speed_scale)
        H, J, dJ = self.robot.pinocchio_terms(q, qd)
        if ref is None:
            x_ref = xd_ref = xdd_ref = _Z3
        else:
            x_ref, xd_ref, xdd_ref = ref.x_m, ref.xd_m_s, ref.xdd_m_s2
        ws.serial += 1
        f = FusedTick._make(fused_vic_tick(
            ws.wf, ws.wi, H, J, dJ, q, qd,
            obstacles.a_m, obstacles.b_m, obstacles.radius_m,
            obstacles.va_m_s, obstacles.vb_m_s, obstacles.aa_m_s2, obstacles.ab_m_s2,
            q if q_ref is None else q_ref, x_ref, xd_ref, xdd_ref, ref is not None, float(dt_s), *static,
        ))
        if f.fault != FAULT_NONE:
            if f.fault == FAULT_STATE:
                check_state_finite(q, qd)  # raises NonFiniteError with its message: the caller holds
            return self._hold(q, qd, dt_s, "controller produced a non-finite acceleration")
        return TickResult(ws.wf[ws.qdd_slice].copy(), region=REGIONS[f.region], raw=(f, ref, t_s, ws, ws.serial),
                          ssm=SSMState(f.ssm_margin_m, f.ssm_scale, f.ssm_pair) if self.ssm is not None else None,
                          saturated=f.saturated)

    def _fused_setup(self, n_obstacles: int):
        """The workspace and the kernel arguments fixed for this tick object and obstacle count
        (built once: packing ~40 arguments per tick cost microseconds)."""
        hit = self._fused_cache.get(n_obstacles)
        if hit is not None:
            return hit
        robot, caps, rp, p = self.robot, self.robot.capsules, self.risk_params, self.controller.params
        tab = self.risk_space.table(n_obstacles)
        code, gains, _, _ = self.task.kernel_args(0.0, 1.0)
        use = self.a_max is not None
        lim = self.limits
        box = lim is not None
        static = (
            robot.p_last_tool_m, robot.R_last_tool,
            caps.link, caps.a_link_m, caps.b_link_m, caps.radius_m, self.risk_space._support,
            tab.ia, tab.ib, tab.link_a, tab.link_b, tab.obstacle_index, tab.n_obstacle_pairs, tab.movable,
            robot.q_min_rad, robot.q_max_rad, float(rp.dbar_C_m), float(rp.dbar_self_m), float(rp.dbar_J_rad),
            PHI_CODES[rp.phi], bool(rp.obstacle_velocity), MIN_CENTRE_DIST_M,
            code, gains,
            float(p.k_r), float(p.b_r), float(p.sigma_thre), PSI_CODES[p.psi], float(p.qd_thre_rad_s),
            self.a_max if use else _NO_LIMIT, use,
            lim.q_min_rad if box else _NO_LIMIT, lim.q_max_rad if box else _NO_LIMIT,
            lim.v_max_rad_s if box else _NO_LIMIT, lim.a_max_rad_s2 if box else _NO_LIMIT, box,
            self.ssm is not None, *self._ssm_kernel_args,
        )
        ws = FusedWorkspace(robot.n, int(caps.link.shape[0]), int(n_obstacles), int(tab.ia.shape[0]))
        views = ws.views()
        off = (views["qdd"].ctypes.data - ws.wf.ctypes.data) // ws.wf.itemsize
        ws.qdd_slice = slice(off, off + robot.n)
        self._fused_cache[n_obstacles] = hit = (ws, static)
        return hit


def _ssm_args(ssm: SSMParams) -> tuple:
    return (float(ssm.reaction_s), float(ssm.uncertainty_m), float(ssm.band_m),
            ISO_HUMAN_SPEED_M_S if ssm.human_speed == "iso" else 0.0)


_NO_SSM_ARGS = (0.0, 0.0, 1.0, 0.0)
# RiskState's per-row fields and ToolState's fields, as FusedWorkspace names them
_ROW_FIELDS = ("pair", "kind", "r", "r_plus", "dphi", "J_r", "J", "drift", "w", "r_plus_dot", "x_robot_m", "x_other_m")
_TOOL_FIELDS = ("tool_x", "tool_R", "tool_J", "tool_v", "tool_w", "tool_a", "tool_al")
_NO_SSM = SSMState(float("inf"), 1.0, -1)
_HOLD_SSM = SSMState(float("inf"), 0.0, -1)  # a fault holds the task too
_Z3 = np.zeros(3)
_NO_LIMIT = np.ones(0)
