"""``riskspace bench``: controller tick timing on the standard scene.

Standard scene: the NTU arm on Experiment 1's triangle (Cartesian impedance, §4.3 parameters),
one Kinect-v1 human (19 bone capsules) standing in front of the arm with the right hand
reaching for the forearm, so several obstacle pairs are inside d_C; plus the self pairs and
the 12 joint-limit pairs (both sides of 6 joints). One tick = kinematics (pinocchio), every
distance, risk rows, J, Jdot qd, SVD, the law (22) and the integration step, timed in closed
loop with ``time.perf_counter_ns``.

Engines (:class:`app.backend.Backend`, passed once to the ControlTick): ``numba`` (the loop's
default: the fused compiled tick), ``numpy`` (the plain reference path) and ``coal`` (distances by
coal, the rest as numpy).
"""

from __future__ import annotations

import gc
import time
from collections import Counter

import numpy as np

from app.backend import Backend
from app.control.impedance import VICParams, VirtualImpedance
from app.control.limits import JointLimits
from app.control.ssm import SSMParams
from app.control.tasks import CartesianImpedance
from app.control.tick import ControlTick
from app.control.trajectory import triangle
from app.risk.space import KIND_NAMES, RiskParams
from app.robot.model import RobotModel
from app.sim.human import human_joints, joints_to_capsules
from app.sim.integrator import integrate

PAPER_TICK_US = 50.0  # 20 kHz (§4.1)


def standard_scene(robot: RobotModel):
    q0 = robot.q_home_rad.copy()
    kin = robot.kinematics(q0, np.zeros(robot.n))
    a, b = robot.capsules_world(kin)
    forearm_mid = 0.5 * (a[3] + b[3])
    joints = human_joints([0.95, -0.05, 0.0], yaw_rad=np.pi, reach_right_m=forearm_mid + [0.12, 0.0, 0.05])
    obstacles = joints_to_capsules(joints)
    task = CartesianImpedance(triangle(robot.tool(kin).x_m, size_m=0.2, edge_time_s=1.5))
    return q0, obstacles, task


def run_bench(engine: Backend | str = Backend.NUMBA, ticks: int = 20000, dt_s: float = 5e-5, warmup: int = 200,
              bounded: bool = True, controller: str = "vic") -> dict:
    """``engine``: a Backend or its name. ``bounded``: the engine's tick (joint-limit box with
    prioritised saturation, and SSM); otherwise the paper's law with the uniform acceleration bound.
    ``controller="cbf"``: the control-barrier QP filter (app.control.cbf, not in the paper) in the
    engine's bounded tick at the loop's 1 kHz (``dt_s`` 1 ms), the "cbf tick" line."""
    backend = Backend.parse(engine)
    robot = RobotModel()
    q, obstacles, task = standard_scene(robot)
    vic = VirtualImpedance(VICParams())
    if controller == "cbf":
        from app.control.cbf import CBFFilter, CBFParams

        dt_s = 1e-3
        vic = CBFFilter(robot, CBFParams(rate_hz=1.0 / dt_s), q_home_rad=q)  # a QP every tick: its full cost
    if bounded:
        tick = ControlTick(robot, vic, task, RiskParams(), limits=JointLimits.of_robot(robot), ssm=SSMParams(),
                           backend=backend)
    else:
        tick = ControlTick(robot, vic, task, RiskParams(), backend=backend)
    qd = np.zeros(robot.n)
    times = np.empty(ticks, dtype=np.int64)
    rows = Counter()
    q_min, q_max = robot.q_min_rad, robot.q_max_rad
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for k in range(-warmup, ticks):
            t0 = time.perf_counter_ns()
            res = tick(q, qd, obstacles, max(k, 0) * dt_s, dt_s)
            q, qd = integrate(q, qd, res.qdd_rad_s2, dt_s, q_min, q_max)
            t1 = time.perf_counter_ns()
            if k >= 0:
                times[k] = t1 - t0
                if k % 97 == 0 and res.risk is not None:
                    rows.update(KIND_NAMES[x] for x in res.risk.kind)
    finally:
        if gc_was:
            gc.enable()
    us = times / 1e3
    st = tick.risk_space.evaluate(robot.kinematics(q, qd), obstacles, tick.risk_params)
    samples = max(1, (ticks + 96) // 97)
    med = float(np.median(us))
    return {
        "engine": backend.value if controller == "vic" else f"{controller} tick",
        "mode": "bounded+ssm" if bounded else "paper",
        "ticks": int(ticks),
        "median_us": med,
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "ticks_per_s": 1e6 / med,
        "meets_20kHz": bool(med <= PAPER_TICK_US),
        "controller": controller,
        "obstacle_capsules": obstacles.count,
        "pairs": {"cartesian": int(st.d_cart_m.size), "joint_limit": int(st.d_joint_rad.size)},
        "mean_active_rows": {k: v / samples for k, v in sorted(rows.items())},
    }


def format_report(results: list[dict]) -> str:
    lines = [f"{'engine':8s} {'mode':12s} {'median':>9s} {'p99':>9s} {'ticks/s':>10s}  20 kHz?"]
    for r in results:
        fits = "yes" if r["meets_20kHz"] else "no"
        if r.get("controller", "vic") != "vic":  # not the paper's law: it runs on the 1 kHz loop
            fits += f" (1 kHz: {'yes' if r['median_us'] <= 1000.0 else 'no'})"
        lines.append(
            f"{r['engine']:8s} {r['mode']:12s} {r['median_us']:7.1f}us {r['p99_us']:7.1f}us {r['ticks_per_s']:10.0f}  {fits}"
        )
    r0 = results[0]
    lines.append(
        f"scene: {r0['obstacle_capsules']} human capsules, {r0['pairs']['cartesian']} Cartesian pairs, "
        f"{r0['pairs']['joint_limit']} joint-limit pairs; mean active rows {r0['mean_active_rows']}"
    )
    return "\n".join(lines)
