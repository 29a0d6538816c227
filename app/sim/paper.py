"""The paper's §4.2 simulations on this arm: ``riskspace reproduce sim1|sim2|sim3|all --out DIR``.

Common setup (§4.1): control cycle 0.05 ms (20 kHz), k_r and b_r critically damped at a 100 Hz
bandwidth (w = 2 pi 100 rad/s), phi(r) = r^3 / 3, qd_thre = 10 rad/s, spherically extended
segments for robot and obstacles. The paper's arm is idealised in these simulations (no
actuator limits), so the acceleration bound is off here; the live loop keeps the robot's limits.

The original controllers' gains are not published. We give them the same 100 Hz critically
damped bandwidth as the risk dynamics (joint impedance in sim1; Cartesian impedance in sim2),
except sim3, whose gains the paper states (K_x = 10, B_x = 6.3246).

Each function returns a JSON-able metrics dict; where this arm does not reproduce a claim of the
paper the dict says so under ``claims`` (each claim with ``holds`` true/false), nothing is tuned
per result; each claim carries its measured ``value``. ``reproduce`` writes the JSON and the
figure that ``app.sim.figures`` draws from the same metrics and runs (PNG at 200 dpi + PDF).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.control.baselines import TransposeJacobian, VelocityLevel
from app.control.cbf import CBFFilter
from app.control.impedance import VICParams, VirtualImpedance
from app.control.regions import REGION_INDEX, REGIONS
from app.control.tasks import CartesianImpedance, JointImpedance
from app.control.tick import ControlTick
from app.control.trajectory import FixedPoint, Polygon
from app.geometry.capsules import ObstacleCapsules
from app.risk.space import RiskParams
from app.robot.model import RobotModel
from app.sim import figures
from app.sim.figure_style import save
from app.sim.obstacles import Static
from app.sim.report import region_stats
from app.sim.simulation import Simulation

DT_S = 5e-5  # 20 kHz (§4.1)
K_X, B_X = 10.0, 6.3246  # Cartesian impedance gains the paper states for §4.2 (critically damped)
BANDWIDTH_RAD_S = 2 * np.pi * 100.0  # 100 Hz, critically damped (§4.1)
S_P, S_BO = REGION_INDEX["S_p"], REGION_INDEX["S_Bo"]
CBF_LABEL = "cbf (not in the paper)"  # sim3's extra curve: the control-barrier QP filter, app.control.cbf
CBF_DT_S = 1e-3  # it runs on the live loop's 1 kHz (a velocity-level QP; 20 kHz would only repeat it)


@dataclass(frozen=True)
class Run:
    trace: dict
    dt_s: float


def _run(robot, controller, task, risk_params, obstacles, q0, duration_s, dt_s=DT_S, every=1, sigma_r=False, a_max=None) -> Run:
    tick = ControlTick(robot, controller, task, risk_params, a_max=a_max)
    sim = Simulation(tick, Static(obstacles) if isinstance(obstacles, ObstacleCapsules) else obstacles, dt_s, q0, with_sigma_r=sigma_r)
    return Run(sim.run(duration_s, every).arrays(), dt_s * every)


def sp_reentries(region: np.ndarray) -> int:
    """How often the run enters S_p again after it first entered S_Bo."""
    region = np.asarray(region)
    bo = np.flatnonzero(region == S_BO)
    if bo.size == 0:
        return 0
    tail = region[bo[0]:]
    return int(np.count_nonzero((tail[1:] == S_P) & (tail[:-1] != S_P)))


def _ball_beyond_tool(robot, q0, distance_m: float, radius_m: float) -> np.ndarray:
    """Centre of a ball on the hand's axis, ``distance_m`` from the hand capsule's surface."""
    a, b = robot.capsules_world(robot.kinematics(q0, np.zeros(robot.n)))
    hand = int(np.argmax(robot.capsules.link))
    u = (b[hand] - a[hand]) / np.linalg.norm(b[hand] - a[hand])
    return b[hand] + u * (distance_m + robot.capsules.radius_m[hand] + radius_m)


# ----------------------------------------------------------------------------------- sim 1
SIM1_POSES = (np.array([0.0, 0.6, 0.0, 1.2, 0.0, 0.3]), np.array([0.5, 1.0, -0.6, 0.7, 0.8, -0.4]))
SIM1_SIGMAS = (1e-1, 1e-3, 1e-5)


def sim1(robot: RobotModel | None = None, duration_s: float = 0.2) -> tuple[dict, dict]:
    """Fig. 5: consistency of the risk dynamics across poses, and the boundary layer's size.

    Two poses, a ball on the hand's axis at the same distance (same initial risk, one active
    row), joint impedance holding the initial pose. Buffer dbar_C = 15 cm so that only the hand
    pair is active (the paper's one-dimensional case)."""
    robot = robot or RobotModel()
    rp = RiskParams(dbar_C_m=0.15, phi="paper")
    r0 = 0.519  # r_+ = r^3/3 = 0.0466, as in Fig. 4
    R = 0.05
    runs: dict[float, list[Run]] = {}
    for sigma_thre in SIM1_SIGMAS:
        runs[sigma_thre] = []
        for q0 in SIM1_POSES:
            ball = ObstacleCapsules.spheres([_ball_beyond_tool(robot, q0, rp.dbar_C_m * (1 - r0), R)], R)
            ctrl = VirtualImpedance(VICParams.critically_damped(BANDWIDTH_RAD_S, sigma_thre=sigma_thre))
            task = JointImpedance(q0, K_q=BANDWIDTH_RAD_S**2, B_q=2 * BANDWIDTH_RAD_S)
            runs[sigma_thre].append(_run(robot, ctrl, task, rp, ball, q0, duration_s))
    # consistency: both poses' ||r_+|| while both are in S_p (the initial approach)
    diffs = [_sp_diff(a, b) for a, b in runs.values()]
    # the same approach with constant damping (b_f = 1: qd_thre out of reach), at dt and dt/5:
    # separates the pose dependence that (33) introduces by design from the sampling error
    const = []
    for dt in (DT_S, DT_S / 5):
        pair = []
        for q0 in SIM1_POSES:
            ball = ObstacleCapsules.spheres([_ball_beyond_tool(robot, q0, rp.dbar_C_m * (1 - r0), R)], R)
            ctrl = VirtualImpedance(VICParams.critically_damped(BANDWIDTH_RAD_S, sigma_thre=1e-5, qd_thre_rad_s=1e4))
            task = JointImpedance(q0, K_q=BANDWIDTH_RAD_S**2, B_q=2 * BANDWIDTH_RAD_S)
            pair.append(_run(robot, ctrl, task, rp, ball, q0, 0.03, dt_s=dt))
        const.append(_sp_diff(*pair))
    per_sigma = {}
    for sigma_thre, rr in runs.items():
        per_sigma[f"{sigma_thre:g}"] = {
            "final_risk_norm": [float(r.trace["r_plus_norm"][-1]) for r in rr],
            "Sp_reentries": [sp_reentries(r.trace["region"]) for r in rr],
            "max_active_rows": [int(r.trace["m"].max()) for r in rr],
            "time_in_region_s": [region_stats(r.trace["region"], r.dt_s)[0] for r in rr],
        }
    finals = [np.mean(per_sigma[f"{s:g}"]["final_risk_norm"]) for s in SIM1_SIGMAS]
    reent = {s: per_sigma[f"{s:g}"]["Sp_reentries"] for s in SIM1_SIGMAS}
    a0 = runs[SIM1_SIGMAS[0]]
    r0n = float(a0[0].trace["r_plus_norm"][0])
    metrics = {
        "initial_risk_norm": [float(r.trace["r_plus_norm"][0]) for r in a0],
        "max_risk_diff_in_Sp": float(max(diffs)),
        "max_risk_diff_in_Sp_constant_damping": {"dt": const[0], "dt/5": const[1]},
        "note_consistency": (
            "In continuous time the risk dynamics in S_p are pose independent by construction (24). Two things "
            "make the sampled runs differ: the variable damping (33) engages when ||qd|| > qd_thre = 10 rad/s, "
            "which happens at different times in the two poses at this 100 Hz bandwidth (max_risk_diff_in_Sp); "
            "with constant damping what remains is the zero-order-hold sampling error, first order in dt "
            "(max_risk_diff_in_Sp_constant_damping shrinks 5x with dt/5)."
        ),
        "per_sigma_thre": per_sigma,
        "claims": {
            "risk dynamics identical across poses in S_p (paper settings, b_f of (33) active)": {
                "holds": bool(max(diffs) < 1e-3 * r0n), "value": {"max difference of ||r+|| in S_p": float(max(diffs))},
            },
            "identical across poses in S_p with constant damping, up to O(dt) sampling error": {
                "holds": bool(const[0] < 1e-2 * r0n and const[1] < 0.3 * const[0]), "value": {"max difference of ||r+|| in S_p at dt, dt/5": const},
            },
            "larger sigma_thre converges to a larger risk": {
                "holds": bool(finals[0] > finals[1] > finals[2]), "value": {"final ||r+|| at sigma_thre = 1e-1, 1e-3, 1e-5": finals},
            },
            "sigma_thre = 1e-1 never re-enters S_p": {
                "holds": bool(max(reent[1e-1]) == 0), "value": {"S_p re-entries of pose 1, 2": reent[1e-1]},
            },
            "smaller sigma_thre re-enter S_p": {
                "holds": bool(min(reent[1e-3]) > 0 and min(reent[1e-5]) > 0),
                "value": {"S_p re-entries of pose 1, 2 at 1e-3": reent[1e-3], "at 1e-5": reent[1e-5]},
            },
        },
    }
    return metrics, {"runs": runs}


def _sp_diff(a: Run, b: Run) -> float:
    both = (a.trace["region"] == S_P) & (b.trace["region"] == S_P)
    first = np.flatnonzero(~both)
    upto = first[0] if first.size else both.size
    return float(np.max(np.abs(a.trace["r_plus_norm"][:upto] - b.trace["r_plus_norm"][:upto]))) if upto else 0.0


# ----------------------------------------------------------------------------------- sim 2
def sim2(robot: RobotModel | None = None, duration_s: float = 2.0, a_max="robot") -> tuple[dict, dict]:
    """Fig. 6: (a) near a kinematic singularity of J_r, (b) at the activation boundary (r_+ ~ 0),
    Cartesian impedance leading the tool toward the obstacle.

    Unlike sim1/sim3 this runs with the arm's acceleration limits: in the boundary layer the law's
    gain is k_r / sigma_thre, so at the 100 Hz bandwidth case (a) asks for ~1e10 rad/s^2 and, run
    unbounded, whips the arm into a self collision (``a_max=None`` shows it)."""
    robot = robot or RobotModel()
    a_max = robot.a_max_rad_s2 if isinstance(a_max, str) else a_max
    rp = RiskParams(dbar_C_m=0.25, phi="paper")
    w = BANDWIDTH_RAD_S
    vic = VICParams.critically_damped(w, sigma_thre=1e-2)
    R = 0.05
    out, extra = {}, {}
    # (a) arm nearly stretched forward, ball on the hand's axis: moving the tool along the arm is
    # (almost) impossible, so J_r is nearly singular while r_+ is large.
    q_a = np.array([0.0, np.pi / 2 - 0.05, 0.0, 0.02, 0.0, 0.0])
    kin_a = robot.kinematics(q_a, np.zeros(6))
    x0 = robot.tool(kin_a).x_m
    shoulder = kin_a.p_world_link[1]
    u = (x0 - shoulder) / np.linalg.norm(x0 - shoulder)  # on the shoulder-tool line
    ball_a = x0 + u * (0.06 + robot.capsules.radius_m[-1] + R)
    task_a = CartesianImpedance(FixedPoint(x0), K_x=K_X, B_x=B_X)
    # (b) the ball just outside the buffer; the task's target is inside the ball.
    q_b = np.array([0.0, 0.6, 0.0, 1.2, 0.0, 0.3])
    ball_b = _ball_beyond_tool(robot, q_b, rp.dbar_C_m + 0.002, R)
    task_b = CartesianImpedance(FixedPoint(ball_b), K_x=K_X, B_x=B_X)
    for key, q0, ball, task in (("a", q_a, ball_a, task_a), ("b", q_b, ball_b, task_b)):
        run = _run(robot, VirtualImpedance(vic), task, rp, ObstacleCapsules.spheres([ball], R), q0, duration_s, sigma_r=True, a_max=a_max)
        tr = run.trace
        reg = tr["region"]
        outside = np.flatnonzero(~np.isin(reg, [S_BO, REGION_INDEX["S_o"]]))  # Theorem: ends in S_Bo or S_o
        i_settle = outside[-1] + 1 if outside.size else 0
        settled = i_settle < 0.8 * reg.size
        t_settle = float(tr["t_s"][i_settle]) if settled else None
        rn = tr["r_plus_norm"]
        half = rn[reg.size // 2 :]
        out[key] = {
            "settles_in_S_Bo_or_S_o": bool(settled),
            "time_to_settle_s": t_settle,
            "final_region": REGIONS[int(reg[-1])],
            "max_risk_norm": float(np.nanmax(rn)),
            "final_risk_norm": float(rn[-1]),
            "bounded": bool(np.all(np.isfinite(rn)) and np.max(half) <= np.max(rn[: reg.size // 2])),
            "min_distance_m": float(np.nanmin(tr["min_obstacle_distance_m"])),
            "min_self_distance_m": float(np.nanmin(tr["min_self_distance_m"])),
            "max_joint_accel_rad_s2": float(np.max(np.abs(tr["qdd"]))),
            "sigma_r_min_initial": float(tr["sigma_r_min"][0]),
            "region_switches": region_stats(reg, run.dt_s)[1],
            "time_in_region_s": region_stats(reg, run.dt_s)[0],
        }
        extra[key] = run
    out["claims"] = {
        "(a) starts in the boundary layer near the J_r singularity": {
            "holds": bool(extra["a"].trace["region"][0] == S_BO),
            "value": {"initial region": REGIONS[int(extra["a"].trace["region"][0])], "initial sigma_min(J_r)": out["a"]["sigma_r_min_initial"]},
        },
        **{f"({k}) converges to S_Bo (or S_o) in finite time, bounded": {
            "holds": out[k]["settles_in_S_Bo_or_S_o"] and out[k]["bounded"],
            "value": {"settles after [s]": out[k]["time_to_settle_s"], "final region": out[k]["final_region"],
                      "max ||r+||": out[k]["max_risk_norm"]},
        } for k in "ab"},
        "never collides (obstacle or self)": {
            "holds": bool(min(out[k][f] for k in "ab" for f in ("min_distance_m", "min_self_distance_m")) > 0),
            "value": {"min obstacle distance [cm]": 100 * min(out[k]["min_distance_m"] for k in "ab"),
                      "min self distance [cm]": 100 * min(out[k]["min_self_distance_m"] for k in "ab")},
        },
    }
    out["setup"] = {"sigma_thre": vic.sigma_thre, "dbar_C_m": rp.dbar_C_m}
    return out, extra


# ----------------------------------------------------------------------------------- sim 3
def sim3(robot: RobotModel | None = None, duration_s: float = 3.0, k_r: float | None = None, b_r: float | None = None) -> tuple[dict, dict]:
    """Fig. 7: VIC vs transpose-Jacobian (34) vs velocity-level (35), a ball near the tool, and
    the extra ``CBF_LABEL`` run (not in the paper: app.control.cbf, at 1 kHz).

    The tool's reference runs along a straight line through the ball's centre and back (quintic
    timing); all three start from the same pose at rest at the line's start, outside the buffer
    (dbar_C = 34.67 cm so that lambda(dbar) = 0.15)."""
    robot = robot or RobotModel()
    R = 0.05
    x_start, ball = np.array([0.35, -0.40, 0.95]), np.array([0.45, 0.25, 0.95])
    x_end = ball + 0.3 * (ball - x_start)  # the reference runs through the ball's centre
    q0 = robot.position_ik(x_start, robot.q_home_rad)
    ref = Polygon(np.array([x_start, x_end]), edge_time_s=duration_s / 2)
    K_x, B_x = K_X, B_X
    rp = RiskParams(dbar_C_m=0.3467, phi="paper")
    w = BANDWIDTH_RAD_S
    k_r = w**2 if k_r is None else k_r
    b_r = 2 * w if b_r is None else b_r
    obstacles = ObstacleCapsules.spheres([ball], R)
    task = CartesianImpedance(ref, K_x=K_x, B_x=B_x)
    controllers = {
        "VIC": VirtualImpedance(VICParams(k_r=k_r, b_r=b_r, sigma_thre=1e-2)),
        "TJ": TransposeJacobian(k_r=k_r, b_r=b_r, K_x=K_x, B_x=B_x),
        "VL": VelocityLevel(d_m=0.15, n_exp=7, v0=1.0, K_x=K_x),
        CBF_LABEL: CBFFilter(robot, q_home_rad=q0),  # not in the paper: a modern baseline beside (34), (35)
    }
    dt = DT_S
    out, extra = {}, {}
    for name, ctrl in controllers.items():
        run = _run(robot, ctrl, task, rp, obstacles, q0, duration_s, dt_s=CBF_DT_S if name == CBF_LABEL else dt)
        tr = run.trace
        out[name] = {
            "min_distance_m": float(np.nanmin(tr["min_obstacle_distance_m"])),
            "max_risk_norm": float(np.nanmax(tr["r_plus_norm"])),
            "max_tracking_error_m": float(np.nanmax(tr["tracking_error_m"])),
            "rms_tracking_error_m": float(np.sqrt(np.nanmean(tr["tracking_error_m"] ** 2))),
            "max_joint_accel_rad_s2": float(np.max(np.abs(tr["qdd"]))),
        }
        extra[name] = run
    vl = controllers["VL"]
    out["note_lambda_36"] = (
        f"with (36) as printed (d_m = 15 cm, n = 7), lambda(34.67 cm) = {vl.lam(rp.dbar_C_m):.4f}, not the 0.15 the "
        f"paper states; lambda = 0.15 is reached at {0.15 / 0.15 ** (1 / 7) * 100:.2f} cm. The paper's values are kept."
    )
    out["note_cbf"] = (
        f"'{CBF_LABEL}': a control-barrier QP safety filter (pink + daqp, margin "
        f"{controllers[CBF_LABEL].params.margin_m:g} m, at 1 kHz) shown beside the paper's baselines; the paper's claims "
        "below compare VIC, TJ and VL only."
    )
    v, t, l = out["VIC"], out["TJ"], out["VL"]
    paper3 = (v, t, l)
    out["claims"] = {
        "VIC has the lowest risk": {
            "holds": bool(v["max_risk_norm"] < min(t["max_risk_norm"], l["max_risk_norm"])),
            "value": {"max ||r+|| of VIC, TJ, VL": [m["max_risk_norm"] for m in paper3]},
        },
        "VIC keeps a larger closest distance than TJ and VL": {
            "holds": bool(v["min_distance_m"] > max(t["min_distance_m"], l["min_distance_m"])),
            "value": {"min distance of VIC, TJ, VL [cm]": [100 * m["min_distance_m"] for m in paper3]},
        },
        "TJ has the largest tracking error": {
            "holds": bool(t["max_tracking_error_m"] > max(v["max_tracking_error_m"], l["max_tracking_error_m"])),
            "value": {"max tracking error of VIC, TJ, VL [cm]": [100 * m["max_tracking_error_m"] for m in paper3]},
        },
    }
    out["setup"] = {"dbar_C_m": rp.dbar_C_m, "d_m_m": vl.d_m}
    return out, extra


SIMS = {"sim1": (sim1, figures.sim1_figure), "sim2": (sim2, figures.sim2_figure), "sim3": (sim3, figures.sim3_figure)}


def reproduce(which: str, out_dir: Path, robot: RobotModel | None = None) -> dict[str, dict]:
    names = list(SIMS) if which == "all" else [which]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    robot = robot or RobotModel()
    results = {}
    for name in names:
        fn, draw = SIMS[name]
        metrics, extra = fn(robot)
        metrics = json_clean(metrics)  # the figure shows the numbers exactly as the JSON has them
        metrics["figures"] = [p.name for p in save(draw(metrics, extra), out_dir, name)]
        (out_dir / f"{name}.json").write_text(json.dumps(metrics, indent=2, allow_nan=False))
        results[name] = metrics
    return results


def json_clean(o):
    """Plain JSON values: numpy scalars/arrays to Python, NaN and inf to null (strict JSON)."""
    if isinstance(o, dict):
        return {str(k): json_clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_clean(o.tolist())
    if isinstance(o, (np.bool_, bool)):
        return bool(o)
    if isinstance(o, (np.integer, int)):
        return int(o)
    if isinstance(o, (np.floating, float)):
        return float(o) if np.isfinite(o) else None
    return o
