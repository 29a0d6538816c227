r"""CBFFilter: a modern baseline beside the paper's — a control-barrier QP safety filter (pink + daqp).

Not in the paper. Researchers compare against differential-IK QPs with control barrier
functions (pink, mink, OSCBF); this is one on the same arm, task, capsules and people:

.. math::

    \dot q_{cmd} = \arg\min_{v}\; \tfrac12\|W_x(J_{tool} v + K e_x)\|^2
                   + \tfrac12 w_q^2\|v + K (q - q_{home})\|^2 + \tfrac12\epsilon\|v\|^2

    \text{s.t.}\quad J_{d,i}\, v \ge -\alpha\,(d_i - \mathrm{margin}) - \hat n_i^T v_{obs,i}
    \quad \text{(every pair with movable geometry, app.control.barriers)}

    \qquad \tfrac12 (q_{min} - q) \le T v \le \tfrac12 (q_{max} - q) \;\text{(pink's ConfigurationLimit)},
    \quad |v| \le \dot q_{max} \;\text{(pink's VelocityLimit)}

Cost: pink's ``FrameTask`` on the tool frame (position only, cost 1 /m; its target is the task's
reference ``x_r`` shifted by ``ẋ_r / K`` so that its proportional law ``v = K (x_target - x)``
carries the reference velocity as a feed-forward: ``ẋ = ẋ_r + K (x_r - x)``; the target
orientation is the current one, i.e. the orientation is free as in the Cartesian impedance
task's pure damping) and a low-weight ``PostureTask`` toward the home pose (cost
``POSTURE_COST`` /rad: the null space). With the ``hold`` task, the posture task alone at cost 1.
pink's gain is ``K T`` (T: the tick; pink's tasks close that fraction of their error per step).

The QP is assembled from pink's own task matrices and limits — each task's ``compute_jacobian``
and ``compute_error`` (pink's objective ``½||W(J Δq + g e)||²`` with gain ``g = K T``), written in
velocity ``v = Δq / T``, and the ``G Δq <= h`` rows of pink's ConfigurationLimit and VelocityLimit
as ``G v <= h / T`` — and solved by daqp directly (``daqp.solve``; :func:`pink.solve_ik` would do
the same through qpsolvers, with ~3x the Python overhead per tick). The barrier rows, normalised
to unit rows, are stacked under pink's. They are our own, not ``pink.barriers``: pink's barriers
are functions of ``q`` only (``J_h Δq/T + α h(q) >= 0``), with no term for an obstacle that moves
on its own; ours carry ``n̂ᵀ v_obs`` (the person's filtered velocity) and use the risk space's own
capsule distances (the same compiled distance kernel, the same pair table).

Infeasible QP (the person closes faster than the limits let the arm retreat, or a row no joint
can satisfy): the "get no closer" relaxation — the task is dropped and every barrier row that
demanded escape (``b_i > 0``) becomes ``J_d,i v >= 0`` (the arm itself does not approach; ``v = 0``
meets every row, so this QP is always feasible), the others are kept; the cost is the least-
squares miss of the escape the full rows asked for, ``½ Σ (J_d,i v - b_i)²`` over those rows (plus
``ε||v||²``). :attr:`CBFFilter.infeasible_ticks` counts them (observation only: it never changes a
command; evaluate reports it as ``cbf_infeasible_ticks``).

Rate: the QP runs at ``rate_hz`` (200 Hz by default, ``cbf_rate_hz``): on the first tick after the
filter is built or :meth:`CBFFilter.restart_hold` (the engine calls it whenever it sets the state
instead of integrating it: reset, scenario, the drives' sync at arming, a recording's start), then
every ``round(1 / (rate_hz T))``-th tick; in between, the joint-velocity command is held and only
turned into ``q̈`` against the current ``q̇`` and the box. The schedule counts ticks, never time,
so runs and replays stay deterministic bit for bit, a recording starting mid-run included (both
solve on its first tick). Why not every tick: the solve takes ~400 µs median idle on the standard
scene (19 human capsules, 63 barrier rows), and live in ``serve`` at 1 kHz every tick gave a tick
p50 of 736 µs, p99 2.1 ms and 8.5 % overruns; at 200 Hz it fits. Between solves a person at 2 m/s
moves 1 cm, inside the 5 cm margin.

Output: ``q̈ = (q̇_cmd − q̇)/T``, the velocity servo VL uses, bounded by the engine's joint-limit
box (app.control.limits). The QP has already put safety first, so the whole command is the
"avoidance" part (kept first; scaled toward the box as a whole, never cut for a task part) and the
task part is zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import daqp
import numpy as np
import pinocchio as pin

from app import ranges
from app.control.impedance import ControlOutput, active_svd, saturation_of
from app.control.limits import bound_command
from app.control.regions import classify

if TYPE_CHECKING:
    from app.control.barriers import BarrierRows

#: the tunable ranges of :class:`CBFParams` (app.runtime.params reads them from here)
CBF_RANGES = {
    "alpha_1_s": ranges.Range(1e-3, 1e3, "1/s", tune=(0.1, 200.0)),
    "margin_m": ranges.Range(0.0, 0.5, "m", tune=(0.0, 0.3)),
    "K_1_s": ranges.Range(1e-3, 1e4, "1/s", tune=(0.1, 500.0)),
    "rate_hz": ranges.Range(1.0, 1e5, "Hz", tune=(10.0, 20000.0)),
}
POSTURE_COST = 1e-2  # pink cost of the posture task [cost/rad] against the tool's 1 [cost/m]
SELF_MARGIN_M = 0.01  # barrier margin between the arm's own links (enabled self pairs)
TIKHONOV = 1e-9  # pink's damping of the displacement (regularisation only)
EPS_V = 1e-6  # the fallback's velocity regularisation [m^2/rad^2]
_ROW_FLOOR = 1e-9  # a barrier row with ||J_d|| below this is dropped (no joint changes that pair)
_DAQP_OK = (1, 2)  # optimal, soft-optimal


@dataclass(frozen=True)
class CBFParams:
    """``alpha_1_s``: the barrier's class-K gain α (``ḣ >= -α h``); ``margin_m``: the clearance it
    keeps from people (``h = d - margin``); ``K_1_s``: the task's velocity gain."""

    alpha_1_s: float = 10.0
    margin_m: float = 0.05
    K_1_s: float = 20.0
    rate_hz: float = 200.0  # how often the QP is solved (the command is held in between)

    def __post_init__(self):
        for f, r in CBF_RANGES.items():
            r.check(f, getattr(self, f))


@dataclass(frozen=True)
class CBFOutput(ControlOutput):
    """:class:`ControlOutput` plus what the QP did."""

    qd_cmd_rad_s: np.ndarray | None = None  # the QP's joint velocity
    relaxed: bool = False  # the full QP was infeasible: the "get no closer" relaxation answered
    min_h_m: float = float("inf")  # the smallest barrier d - margin over the rows


@dataclass(frozen=True)
class QPSolution:
    qd_cmd_rad_s: np.ndarray
    relaxed: bool
    rows: BarrierRows


class CBFFilter:
    """``compute(risk, kin, task, dt_s, obstacles) -> CBFOutput`` (the interface of
    :class:`~app.control.impedance.VirtualImpedance`, plus the obstacles: ``uses_obstacles``)."""

    name = "cbf"
    uses_obstacles = True  # ControlTick hands the obstacle capsules to compute()

    def __init__(self, robot, params: CBFParams | None = None, q_home_rad=None, track_tool: bool = True,
                 limits=None, a_max=None):
        import pink
        from pink.tasks import FrameTask, PostureTask

        from app.control.barriers import CapsuleBarriers
        from app.risk.space import RiskSpace

        self._pink = pink
        self.robot = robot
        self.params = params or CBFParams()
        self.track_tool = bool(track_tool)
        self.a_max = a_max
        self.infeasible_ticks = 0
        self.solves = 0  # QPs solved (the rest of the ticks held the command)
        self._held: QPSolution | None = None
        self._since = 0  # ticks since the held solution was solved
        self.model = pin.Model(robot.model)  # pink writes its limit objects onto the model: our own copy
        self.data = self.model.createData()
        self._frame = FrameTask("tool", position_cost=1.0, orientation_cost=0.0)
        self._posture = PostureTask(cost=POSTURE_COST if self.track_tool else 1.0)
        self._posture.set_target(np.array(robot.q_home_rad if q_home_rad is None else q_home_rad, float))
        self.barriers = CapsuleBarriers(robot, RiskSpace(robot), self.params.margin_m, SELF_MARGIN_M)
        self.limits = limits

    # ------------------------------------------------------------------ limits
    @property
    def limits(self):
        return self._limits

    @limits.setter
    def limits(self, lim):
        """The engine's joint limits (ControlTick sets them) are pink's too; None: the URDF's."""
        from pink.limits import ConfigurationLimit, VelocityLimit

        self._limits = lim
        src = self.robot
        q_min, q_max, v_max = ((src.q_min_rad, src.q_max_rad, src.v_max_rad_s) if lim is None else
                               (lim.q_min_rad, lim.q_max_rad, lim.v_max_rad_s))
        self.model.lowerPositionLimit = np.array(q_min, float)
        self.model.upperPositionLimit = np.array(q_max, float)
        self.model.velocityLimit = np.array(v_max, float)
        self._pink_limits = [ConfigurationLimit(self.model), VelocityLimit(self.model)]

    # ------------------------------------------------------------------ the QP
    def solve(self, kin, ref, dt_s: float, obstacles) -> QPSolution:
        """The filtered joint velocity at ``kin`` for the task reference ``ref``
        (:class:`~app.control.trajectory.Reference`, ignored with the hold task)."""
        pink, p, T = self._pink, self.params, float(dt_s)
        conf = pink.Configuration(self.model, self.data, kin.q, copy_data=False)
        K = min(p.K_1_s, 1.0 / T)  # pink's gain K T <= 1: at most the whole error per step
        # cost ½||W(J v + K e)||² per task (pink's objective, in velocity v = Δq / T)
        H = TIKHONOV * np.eye(self.robot.n)
        f = np.zeros(self.robot.n)
        tasks = [(self._posture, self._posture.cost)]
        if self.track_tool:
            R = conf.get_transform_frame_to_world("tool").rotation
            self._frame.set_target(pin.SE3(R, ref.x_m + ref.xd_m_s / K))  # feed-forward: v = K (x_r - x) + ẋ_r
            tasks.append((self._frame, self._frame.cost))
        for task, w in tasks:
            WJ = np.multiply(w, task.compute_jacobian(conf).T).T
            We = np.multiply(w, task.compute_error(conf))
            H += WJ.T @ WJ
            f += K * (WJ.T @ We)
        G_l, h_l = self._limit_rows(conf, T)
        rows = self.barriers.rows(kin, obstacles)
        b = rows.lower_bound(p.alpha_1_s)
        norm = np.sqrt(np.einsum("ij,ij->i", rows.J_d, rows.J_d))
        live = norm > _ROW_FLOOR
        G_b = -rows.J_d[live] / norm[live, None]  # J_d v >= b as -J_d v <= -b, unit rows
        v = _daqp(H, f, np.vstack([G_l, G_b]), np.concatenate([h_l, -b[live] / norm[live]]))
        if v is not None:
            return QPSolution(v, False, rows)
        # "get no closer": the task dropped, the escape rows (b > 0) relaxed to J_d v >= 0
        esc = live & (b > 0.0)
        Je, be = rows.J_d[esc], b[esc]
        H2 = Je.T @ Je + EPS_V * np.eye(self.robot.n)
        v = _daqp(H2, -(Je.T @ be), np.vstack([G_l, G_b]),
                  np.concatenate([h_l, -np.minimum(b[live], 0.0) / norm[live]]))
        return QPSolution(np.zeros(self.robot.n) if v is None else v, True, rows)

    def _limit_rows(self, conf, T: float):
        """pink's configuration and velocity limits ``G Δq <= h`` as ``G v <= h / T`` (their rows
        are signed unit rows of the identity)."""
        G, h = [], []
        for lim in self._pink_limits:
            gh = lim.compute_qp_inequalities(conf, T)
            if gh is not None:
                G.append(gh[0])
                h.append(gh[1])
        return np.vstack(G), np.concatenate(h) / T

    def compute(self, risk, kin, task, dt_s: float, obstacles=None) -> CBFOutput:
        from app.geometry.capsules import ObstacleCapsules

        obstacles = ObstacleCapsules.empty() if obstacles is None else obstacles
        every = max(1, int(round(1.0 / (self.params.rate_hz * dt_s))))
        if self._held is None or self._since >= every:
            self._held, self._since = self.solve(kin, task.ref, dt_s, obstacles), 0
            self.solves += 1
        sol = self._held
        self._since += 1
        if sol.relaxed:
            self.infeasible_ticks += 1
        qdd, sat, info = self._bound((sol.qd_cmd_rad_s - kin.qd) / dt_s, kin, dt_s)
        _, sigma, _ = active_svd(risk.J)
        h = sol.rows.h_m
        return CBFOutput(qdd, classify(np.ones_like(sigma)), sigma, np.ones_like(sigma), 1.0, sat, saturation=info,
                         qd_cmd_rad_s=sol.qd_cmd_rad_s, relaxed=sol.relaxed,
                         min_h_m=float(h.min()) if h.size else float("inf"))


    def restart_hold(self) -> None:
        """Solve on the next tick and count the schedule from there: the state was set from outside
        (the held command was solved for another pose), or a recording starts (its replay builds a
        fresh filter, which solves on its first tick too)."""
        self._held, self._since = None, 0

    def _bound(self, qdd_avoid, kin, dt_s):
        """The whole command as the avoidance part, into the joint-limit box (compiled twins of
        app.control.limits, as VIC uses them) or, without limits, app.control.limits.bound_command."""
        lim = self.limits
        if lim is None:
            return bound_command(qdd_avoid, np.zeros_like(qdd_avoid), kin.q, kin.qd, dt_s, None, self.a_max)
        from app.control._kernels import acceleration_box, prioritised_saturation

        box = acceleration_box(kin.q, kin.qd, float(dt_s), lim.q_min_rad, lim.q_max_rad, lim.v_max_rad_s, lim.a_max_rad_s2)
        qdd, info = prioritised_saturation(qdd_avoid, np.zeros_like(qdd_avoid), *box)
        sat = saturation_of(info)
        return qdd, sat.cut, sat


def _daqp(H, f, G, h):
    """``argmin ½ xᵀHx + fᵀx  s.t.  G x <= h`` by daqp, or None when it finds no solution."""
    H = np.ascontiguousarray(H)
    G = np.ascontiguousarray(G)
    x, _, flag, _ = daqp.solve(H, np.ascontiguousarray(f), G, np.ascontiguousarray(h), np.full(h.shape, -1e30))
    if flag not in _DAQP_OK or not np.all(np.isfinite(x)):
        return None
    return np.asarray(x, float)
