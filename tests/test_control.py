"""The control law (14)-(22), its regions (25), damping (33), safety, and the compiled paths
against the plain numpy oracles."""

import numpy as np
import pytest

from app.backend import Backend
from app.control.baselines import TransposeJacobian, VelocityLevel
from app.control.impedance import VICParams, VirtualImpedance, active_svd, damping_factor
from app.control.regions import REGIONS, classify
from app.control.safety import bound_acceleration, hold_command
from app.control.tasks import CartesianImpedance, JointImpedance
from app.control.limits import JointLimits
from app.control.tick import ControlTick
from app.control.trajectory import FixedPoint, Polygon, triangle
from app.errors import ParamError
from app.geometry.capsules import ObstacleCapsules
from app.risk.shaping import psi as psi_fn
from app.risk.space import RiskParams, RiskSpace
from app.robot.model import RobotModel
from app.sim.integrator import integrate
from app.sim.obstacles import Static
from app.sim.simulation import Simulation
from tests.test_risk import _scene

WIDE = RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4)


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


def _risk_and_task(robot, seed, moving=False, cartesian=True):
    q, qd, _, obs = _scene(robot, seed, moving=moving)
    kin = robot.kinematics(q, qd)
    risk = RiskSpace(robot, Backend.NUMPY).evaluate(kin, obs, RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4, obstacle_velocity=moving))
    tool = robot.tool_numpy(kin)
    if cartesian:
        task = CartesianImpedance(triangle(tool.x_m + 0.05)).terms_numpy(robot, kin, tool, 0.4, risk.m > 0)
    else:
        task = JointImpedance(q + 0.1).terms(robot, kin, tool, 0.0, risk.m > 0)
    return kin, risk, task, obs


def test_law_22_equals_14_with_19_and_20(robot):
    """qdd_d from the expanded (22) equals P_bar qdd_r + N_bar qdd_o with (19), (20)."""
    p = VICParams(k_r=100, b_r=20, sigma_thre=0.05)
    vic = VirtualImpedance(p)
    for seed in range(30):
        kin, risk, task, _ = _risk_and_task(robot, seed, moving=seed % 2 == 1)
        out = vic.compute_numpy(risk, kin, task, 1e-3)
        if risk.m == 0:
            continue
        U, s, V = active_svd(risk.J)
        Psi = psi_fn(s, p.sigma_thre, p.psi)
        b_r = damping_factor(kin.qd, p.qd_thre_rad_s, p.b_r, 1e-3) * p.b_r
        c = risk.drift + b_r * risk.w
        qdd_r = -V @ ((U.T @ (p.k_r * risk.r_plus + c)) / s) - b_r * kin.qd  # (19)
        P_bar = V @ np.diag(Psi) @ V.T  # (20)
        N_bar = np.eye(6) - P_bar
        np.testing.assert_allclose(out.qdd_rad_s2, P_bar @ qdd_r + N_bar @ task.qdd_o, rtol=1e-9, atol=1e-9)
        # P_bar, N_bar: PSD and summing to I
        assert np.linalg.eigvalsh(P_bar).min() > -1e-12 and np.linalg.eigvalsh(N_bar).min() > -1e-12


def test_risk_dynamics_in_S_p_are_the_impedance_16(robot):
    """Psi = I: J qdd_d + drift = -b_r rd_+ - k_r r_+ on range(U) (eq 24), for every m, n."""
    p = VICParams(k_r=100, b_r=20, sigma_thre=1e-9)
    vic = VirtualImpedance(p)
    checked = 0
    for seed in range(40):
        kin, risk, task, _ = _risk_and_task(robot, seed, moving=seed % 3 == 0)
        out = vic.compute_numpy(risk, kin, task, 1e-3)
        if out.region != "S_p":
            continue
        U, _, _ = active_svd(risk.J)
        rdd = risk.J @ out.qdd_rad_s2 + risk.drift
        resid = U @ U.T @ (rdd + p.b_r * out.b_f * risk.r_plus_dot + p.k_r * risk.r_plus)
        np.testing.assert_allclose(resid, 0.0, atol=1e-8)
        if U.shape[1] == risk.m:  # full row rank: the impedance holds exactly
            np.testing.assert_allclose(rdd, -p.b_r * out.b_f * risk.r_plus_dot - p.k_r * risk.r_plus, atol=1e-8)
        checked += 1
    assert checked > 10


def test_original_dynamics_untouched_in_null_space(robot):
    """N qdd_o has no effect on the risk: J (qdd_d - P qdd_r) = 0 where Psi = I (eq 23)."""
    vic = VirtualImpedance(VICParams(sigma_thre=1e-9))
    for seed in range(20):
        kin, risk, task, _ = _risk_and_task(robot, seed)
        if risk.m == 0:
            continue
        base = vic.compute_numpy(risk, kin, task, 1e-3).qdd_rad_s2
        bumped = type(task)(**{**task.__dict__, "qdd_o": task.qdd_o + np.arange(6.0)})
        diff = vic.compute_numpy(risk, kin, bumped, 1e-3).qdd_rad_s2 - base
        np.testing.assert_allclose(risk.J @ diff, 0.0, atol=1e-9)


def test_regions_classification():
    assert classify(np.zeros(0)) == "S_o"
    assert classify(np.array([1.0, 1.0])) == "S_p"
    assert classify(np.array([1.0, 0.3])) == "S_Bp"
    assert classify(np.array([0.2, 0.3])) == "S_Bo"
    assert REGIONS == ("S_o", "S_Bo", "S_Bp", "S_p")


def test_damping_factor_33_is_continuous_and_capped():
    qd_thre = 10.0
    speeds = np.linspace(0, 30, 3001)
    bf = np.array([damping_factor(np.array([s, 0, 0, 0, 0, 0]), qd_thre, 20.0, 1e-3) for s in speeds])
    assert np.all(bf >= 1.0) and bf[speeds <= qd_thre].max() == 1.0
    assert np.max(np.abs(np.diff(bf))) < 0.01  # continuous (33 as printed jumps at qd_thre)
    assert bf[-1] == pytest.approx(9.0)  # (30/10)^2
    # capped so that b_f b_r dt <= 1
    assert damping_factor(np.full(6, 1e3), qd_thre, 1000.0, 5e-4) == pytest.approx(2.0)


def test_holds_when_nothing_is_near(robot):
    """No obstacle, no active risk: S_o, and joint impedance holds the pose exactly."""
    q0 = robot.q_home_rad
    tick = ControlTick(robot, VirtualImpedance(), JointImpedance(q0))
    sim = Simulation(tick, Static(ObstacleCapsules.empty()), 1e-3, q0)
    tr = sim.run(0.5).arrays()
    assert np.all(tr["region"] == 0)
    np.testing.assert_array_equal(tr["q"][-1], q0)


def test_nan_inputs_give_safe_hold(robot):
    q0 = robot.q_home_rad
    tick = ControlTick(robot, VirtualImpedance(), JointImpedance(q0))
    qd = np.full(6, 0.5)
    bad_obs = ObstacleCapsules.spheres([[np.nan, 0, 1]], 0.05)
    res = tick(q0, qd, bad_obs, 0.0, 1e-3)
    assert res.out.fault and "NaN" in res.out.fault
    assert np.all(np.sign(res.qdd_rad_s2) == -np.sign(qd))  # brakes
    assert np.all(np.abs(res.qdd_rad_s2) <= robot.a_max_rad_s2 + 1e-12)
    res = tick(np.array([np.nan] * 6), qd, ObstacleCapsules.empty(), 0.0, 1e-3)
    assert res.out.fault and res.risk is None
    res = tick(q0, np.array([np.inf] * 6), ObstacleCapsules.empty(), 0.0, 1e-3)
    np.testing.assert_array_equal(res.qdd_rad_s2, 0.0)  # no trustworthy velocity: no push at all


def test_accelerations_are_bounded_by_the_robot(robot):
    """A ball pressed into the hand: the law wants huge accelerations, the output stays in limits."""
    q0 = robot.q_home_rad
    x = robot.tool(robot.kinematics(q0, np.zeros(6))).x_m
    obs = ObstacleCapsules.spheres([x + [0.05, 0, 0]], 0.05)
    tick = ControlTick(robot, VirtualImpedance(VICParams(k_r=1e6, b_r=2e3)), JointImpedance(q0))
    res = tick(q0, np.zeros(6), obs, 0.0, 1e-3)
    assert res.out.saturated
    assert np.max(np.abs(res.qdd_rad_s2) / robot.a_max_rad_s2) == pytest.approx(1.0)
    qdd, sat = bound_acceleration(np.array([1.0, -200.0]), np.array([10.0, 100.0]))
    assert sat and np.allclose(qdd, [0.5, -100.0])  # direction kept
    np.testing.assert_allclose(hold_command(np.array([1.0, -1.0]), np.array([10.0, 10.0]), 1e-3), [-10.0, 10.0])


def test_params_are_validated():
    with pytest.raises(ParamError, match="sigma_thre"):
        VICParams(sigma_thre=-1)
    with pytest.raises(ParamError, match="k_r"):
        VICParams(k_r=float("nan"))
    with pytest.raises(ParamError, match="linear, smooth"):
        VICParams(psi="cubic")
    with pytest.raises(ParamError, match="dbar_C_m"):
        RiskParams(dbar_C_m=0)
    with pytest.raises(ParamError, match="paper, cubic"):
        RiskParams(phi="quadratic")
    with pytest.raises(ParamError, match="B_q"):
        JointImpedance(np.zeros(6), B_q=0)
    with pytest.raises(ParamError, match="vertices_m"):
        Polygon(np.zeros((1, 3)), 1.0)


#: the tunables (app.runtime.params.SPECS) whose range app.ranges.RANGES owns, by the dataclass field
TUNABLE_RANGES = {"k_r": "k_r", "b_r": "b_r", "sigma_thre": "sigma_thre", "qd_thre_rad_s": "qd_thre_rad_s",
                  "dbar_C_m": "dbar_C_m", "dbar_self_m": "dbar_self_m", "dbar_J_deg": "dbar_J_rad",
                  "ssm_reaction_s": "reaction_s", "ssm_uncertainty_m": "uncertainty_m", "ssm_band_m": "band_m"}


def test_parameter_ranges_come_from_one_table():
    """The dataclasses check app.ranges.RANGES; the live (SPECS) range is the table's ``tune``, inside
    the model's range (``dbar_J`` is tuned in degrees)."""
    import math

    from app.control.ssm import SSMParams
    from app.ranges import RANGES
    from app.runtime.params import SPECS

    for spec_name, name in TUNABLE_RANGES.items():
        r, spec = RANGES[name], SPECS[spec_name]
        assert (spec.lo, spec.hi) == r.tune, spec_name
        lo, hi = (math.radians(v) for v in r.tune) if r.tune_unit == "deg" else r.tune
        assert r.lo <= lo <= hi <= r.hi, name
    for cls, names, prefix in ((VICParams, ("k_r", "b_r", "sigma_thre", "qd_thre_rad_s"), ""),
                               (RiskParams, ("dbar_C_m", "dbar_self_m", "dbar_J_rad"), ""),
                               (SSMParams, ("reaction_s", "uncertainty_m", "band_m"), "ssm_")):
        for name in names:
            r = RANGES[name]
            cls(**{name: r.lo}), cls(**{name: r.hi})  # both ends are valid
            for bad in (r.lo - 1e-3 * (1 + abs(r.lo)), r.hi * 1.01 + 1e-9, float("nan"), True):
                with pytest.raises(ParamError, match=prefix + name):
                    cls(**{name: bad})


# --------------------------------------------------------------- compiled paths == numpy oracles
@pytest.mark.parametrize("psi_preset", ["linear", "smooth"])
def test_compiled_law_matches_numpy(robot, psi_preset):
    for a_max in (None, robot.a_max_rad_s2):
        fast = VirtualImpedance(VICParams(sigma_thre=0.05, psi=psi_preset), a_max=a_max)
        ref = VirtualImpedance(VICParams(sigma_thre=0.05, psi=psi_preset), a_max=a_max)
        for seed in range(30):
            kin, risk, task, _ = _risk_and_task(robot, seed, moving=seed % 2 == 0)
            a, b = fast.compute(risk, kin, task, 1e-3), ref.compute_numpy(risk, kin, task, 1e-3)
            np.testing.assert_allclose(a.qdd_rad_s2, b.qdd_rad_s2, rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(a.sigma, b.sigma, rtol=1e-12, atol=1e-14)
            assert a.region == b.region and a.saturated == b.saturated


def test_compiled_task_and_tool_match_numpy(robot):
    for seed in range(30):
        q, qd, _, _ = _scene(robot, seed)
        kin = robot.kinematics(q, qd)
        t_fast, t_ref = robot.tool(kin), robot.tool_numpy(kin)
        for f in ("x_m", "R_world_tool", "J_x", "v_m_s", "omega_rad_s", "a_drift_m_s2", "alpha_drift_rad_s2"):
            np.testing.assert_allclose(getattr(t_fast, f), getattr(t_ref, f), atol=1e-13, err_msg=f)
        task = CartesianImpedance(triangle(t_ref.x_m + 0.03))
        for active in (False, True):
            a = task.terms(robot, kin, t_fast, 0.7, active)
            b = task.terms_numpy(robot, kin, t_ref, 0.7, active)
            np.testing.assert_allclose(a.qdd_o, b.qdd_o, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("task_kind", ["joint", "cartesian"])
def test_fused_tick_matches_composed_numpy_tick(robot, task_kind):
    for seed in range(15):
        q, qd, _, obs = _scene(robot, seed, moving=True)
        task = JointImpedance(q + 0.05) if task_kind == "joint" else CartesianImpedance(FixedPoint(np.array([0.5, 0.1, 1.0])))
        rp = RiskParams(dbar_C_m=0.5, dbar_self_m=0.2, dbar_J_rad=1.0, obstacle_velocity=True)
        fused = ControlTick(robot, VirtualImpedance(VICParams(sigma_thre=0.02)), task, rp)
        plain = ControlTick(robot, VirtualImpedance(VICParams(sigma_thre=0.02)), task, rp, backend=Backend.NUMPY)
        assert fused.fused and not plain.fused
        a, b = fused(q, qd, obs, 0.3, 1e-3), plain(q, qd, obs, 0.3, 1e-3)
        np.testing.assert_allclose(a.qdd_rad_s2, b.qdd_rad_s2, rtol=1e-9, atol=1e-9)
        assert a.region == b.region == a.out.region
        np.testing.assert_allclose(a.risk.r_plus, b.risk.r_plus, atol=1e-13)
        np.testing.assert_allclose(a.task.qdd_o, b.task.qdd_o, rtol=1e-10, atol=1e-10)
        assert a.task.tracking_error_m == pytest.approx(b.task.tracking_error_m, abs=1e-12)


def test_integrator_is_exact_for_constant_acceleration():
    q, qd, qdd = np.array([0.1, -0.2]), np.array([1.0, 2.0]), np.array([-3.0, 0.5])
    q1, qd1 = integrate(q, qd, qdd, 0.01)
    np.testing.assert_allclose(q1, q + qd * 0.01 + 0.5 * qdd * 1e-4)
    np.testing.assert_allclose(qd1, qd + qdd * 0.01)
    q2, qd2 = integrate(np.array([0.99]), np.array([5.0]), np.array([0.0]), 0.01, np.array([-1.0]), np.array([1.0]))
    assert q2[0] == 1.0 and qd2[0] == 0.0  # hard stop


# --------------------------------------------------------------- baselines (34), (35)
def test_transpose_jacobian_34(robot):
    tj = TransposeJacobian(k_r=100, b_r=20, K_x=10, B_x=6.3246)
    for seed in range(10):
        kin, risk, task, _ = _risk_and_task(robot, seed)
        out = tj.compute(risk, kin, task, 1e-3)
        J = risk.J
        f = -10 * (task.x_m - task.ref.x_m) - 6.3246 * (task.xd_m_s - task.ref.xd_m_s)
        N = np.eye(6) - np.linalg.pinv(J) @ J if risk.m else np.eye(6)
        expect = (J.T @ (-100 * risk.r_plus - 20 * risk.r_plus_dot) if risk.m else 0) + N @ task.J_x.T @ f
        np.testing.assert_allclose(out.qdd_rad_s2, expect, atol=1e-8)


def test_velocity_level_35_36(robot):
    vl = VelocityLevel()
    assert vl.lam(0.10) == 1.0 and vl.lam(0.15) == 1.0
    # (36) as printed: lambda = (d_m / d)^n. The paper says dbar = 34.67 cm gives lambda = 0.15;
    # with d_m = 15 cm, n = 7 it gives 0.0028 (0.15 would need d = 19.67 cm). Kept as printed.
    assert vl.lam(0.3467) == pytest.approx((0.15 / 0.3467) ** 7)
    assert vl.lam(0.15 / 0.15 ** (1 / 7)) == pytest.approx(0.15)
    assert vl.lam(float("inf")) == 0.0
    for seed in range(10):
        kin, risk, task, _ = _risk_and_task(robot, seed)
        dt = 1e-3
        out = vl.compute(risk, kin, task, dt)
        qd_vl = kin.qd + out.qdd_rad_s2 * dt
        lam = vl.lam(risk.closest_distance_m)
        g = risk.closest_grad_d
        qd_task = np.linalg.pinv(task.J_x, rcond=1e-8) @ (-10.0 * (task.x_m - task.ref.x_m))
        # along the avoidance direction: lambda v0 plus the (1 - lambda) share of the task
        assert g @ qd_vl == pytest.approx(lam * 1.0 + (1 - lam) * (g @ qd_task), rel=1e-9, abs=1e-9)
        assert np.linalg.norm(g) > 0


def test_closed_loop_risk_follows_the_impedance_while_psi_is_identity(robot):
    """Simulated closed loop, one active row: r_+ follows the sampled r'' = -b_r r' - k_r r
    (the exact zero-order-hold recursion) while Psi = I and b_f = 1."""
    q0 = robot.q_home_rad
    a, b = robot.capsules_world(robot.kinematics(q0, np.zeros(6)))
    u = (b[-1] - a[-1]) / np.linalg.norm(b[-1] - a[-1])
    obs = ObstacleCapsules.spheres([b[-1] + (0.06 + 0.04 + 0.05) * u], 0.05)
    p = VICParams(k_r=100.0, b_r=20.0, sigma_thre=1e-4)
    dt = 1e-4
    tick = ControlTick(robot, VirtualImpedance(p), JointImpedance(q0, K_q=25.0, B_q=10.0), RiskParams(dbar_C_m=0.15), a_max=None)
    tr = Simulation(tick, Static(obs), dt, q0).run(0.3).arrays()
    sp = np.flatnonzero(tr["region"] != 3)
    upto = sp[0] if sp.size else tr["region"].size
    assert upto > 1000 and tr["m"][:upto].max() == 1
    x, v, ref = tr["r_plus_norm"][0], 0.0, []
    for _ in range(upto):
        ref.append(x)
        acc = -p.b_r * v - p.k_r * x
        x, v = x + v * dt + 0.5 * acc * dt * dt, v + acc * dt
    # observed 5e-5: the O(dt) sampling error of a ZOH law whose J moves within the tick
    np.testing.assert_allclose(tr["r_plus_norm"][:upto], ref, rtol=1e-4, atol=1e-9)


def _waving_arm_run(robot, obstacle_velocity: bool, frequency_hz: float, limits=None):
    from app.sim.obstacles import Sinusoid

    q0 = robot.q_home_rad
    x = robot.tool(robot.kinematics(q0, np.zeros(6))).x_m
    forearm = ObstacleCapsules.make([x + [0.45, 0.0, -0.1]], [x + [0.45, 0.0, 0.15]], 0.05)
    obs = Sinusoid(forearm, np.array([-0.30, 0.0, 0.0]), frequency_hz)  # passes 6 cm from the resting hand
    tick = ControlTick(robot, VirtualImpedance(VICParams()), CartesianImpedance(FixedPoint(x)),
                       RiskParams(obstacle_velocity=obstacle_velocity), limits=limits)
    return Simulation(tick, obs, 1e-3, q0).run(4.0).arrays()


@pytest.mark.parametrize("frequency_hz", [0.5, 1.0])
def test_arm_keeps_away_from_a_moving_person(robot, frequency_hz):
    """§4.3 parameters at 1 kHz inside the arm's limits (q, qd, qdd: the engine's mode): a forearm
    waving at the hand (peak 0.9 / 1.9 m/s). The arm never lets it closer than 5 cm, and with
    the obstacle's velocity in rd_+ (§3.2) it keeps more. At 0.5 Hz it goes back to its task
    between two passes; at 1 Hz the forearm chases it out of its task (no claim there)."""
    lim = JointLimits.of_robot(robot)
    plain = _waving_arm_run(robot, False, frequency_hz, lim)
    moving = _waving_arm_run(robot, True, frequency_hz, lim)
    for tr in (plain, moving):
        assert tr["min_obstacle_distance_m"].min() > 0.05
        assert np.all(np.abs(tr["qdd"]) <= robot.a_max_rad_s2 * (1 + 1e-9))
        assert np.all(np.abs(tr["qd"]) <= robot.v_max_rad_s * (1 + 1e-9))
        if frequency_hz == 0.5:
            assert tr["tracking_error_m"][-1] < 0.05  # and goes back to its task
    assert moving["min_obstacle_distance_m"].min() > plain["min_obstacle_distance_m"].min() + 0.03


def test_simulation_is_deterministic(robot):
    a = _waving_arm_run(robot, True, 1.0)
    b = _waving_arm_run(robot, True, 1.0)
    np.testing.assert_array_equal(a["q"], b["q"])
    np.testing.assert_array_equal(a["qdd"], b["qdd"])
