"""Issue 8: commands inside the arm's limits (prioritised saturation), SSM (ISO/TS 15066), and the
three law defects (VL on the shoulder sphere, the task's orientation rows, the drift's docs)."""

from __future__ import annotations

import numpy as np
import pytest

from app.backend import Backend
from app.control import _kernels as K
from app.control.baselines import TransposeJacobian, VelocityLevel
from app.control.impedance import VICParams, VirtualImpedance
from app.control.limits import JointLimits, acceleration_box, brake_command, prioritised_saturation
from app.control.ssm import SSMParams, ssm_margin
from app.control.tasks import CartesianImpedance, JointImpedance, orientation_weight
from app.control.tick import ControlTick
from app.control.trajectory import FixedPoint, triangle
from app.geometry.capsules import ObstacleCapsules
from app.risk.space import RiskParams, RiskSpace
from app.robot.model import RobotModel
from app.sim.integrator import integrate


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


@pytest.fixture(scope="module")
def limits(robot):
    return JointLimits.of_robot(robot)


def _random_state(robot, rng, near_limits=False):
    lo, hi = robot.q_min_rad, robot.q_max_rad
    if near_limits:
        q = np.where(rng.random(robot.n) < 0.5, lo + rng.uniform(0, 0.05, robot.n), hi - rng.uniform(0, 0.05, robot.n))
    else:
        q = rng.uniform(lo, hi)
    qd = rng.uniform(-1.2, 1.2, robot.n) * robot.v_max_rad_s
    return q, qd


# ------------------------------------------------------------------ the box and its compiled twin
def test_compiled_box_and_saturation_match_numpy(robot, limits):
    rng = np.random.default_rng(1)
    for i in range(400):
        q, qd = _random_state(robot, rng, near_limits=i % 2 == 0)
        dt = [1e-3, 5e-5, 5e-3][i % 3]
        lo, hi, blo, bhi = acceleration_box(q, qd, dt, limits)
        lo2, hi2, blo2, bhi2 = K.acceleration_box(q, qd, dt, limits.q_min_rad, limits.q_max_rad, limits.v_max_rad_s, limits.a_max_rad_s2)
        np.testing.assert_allclose(lo, lo2, rtol=1e-13, atol=1e-9)
        np.testing.assert_allclose(hi, hi2, rtol=1e-13, atol=1e-9)
        assert np.all(lo <= hi)
        a = rng.normal(0, 200, robot.n) * (rng.random() < 0.7)
        b = rng.normal(0, 200, robot.n)
        x, info = prioritised_saturation(a, b, q, qd, dt, limits)
        x2, info2 = K.prioritised_saturation(a, b, lo2, hi2, blo2, bhi2)
        np.testing.assert_allclose(x, x2, rtol=1e-12, atol=1e-9)
        assert info.task_scale == pytest.approx(info2[0], abs=1e-12)
        assert info.avoidance_scale == pytest.approx(info2[1], abs=1e-12)


def test_box_keeps_every_limit_in_closed_loop(robot, limits):
    """Adversarial commands (huge, random, pushing into the limits) integrated for many ticks: q,
    qd and qdd never leave the limits (and every joint can still stop before its limit)."""
    rng = np.random.default_rng(2)
    for dt in (1e-3, 5e-5):
        q, qd = robot.q_home_rad.copy(), np.zeros(robot.n)
        for k in range(3000):
            wild = rng.normal(0, 1e4, robot.n) if k % 7 else np.sign(rng.normal(size=robot.n)) * 1e6
            qdd, _ = prioritised_saturation(wild, rng.normal(0, 1e3, robot.n), q, qd, dt, limits)
            assert np.all(np.abs(qdd) <= limits.a_max_rad_s2 * (1 + 1e-12))
            q, qd = integrate(q, qd, qdd, dt)  # no hard stops: the box alone must hold
            assert np.all(np.abs(qd) <= limits.v_max_rad_s * (1 + 1e-9))
            assert np.all(q >= limits.q_min_rad - 1e-9) and np.all(q <= limits.q_max_rad + 1e-9)


def test_task_is_cut_before_the_avoidance(robot, limits):
    q, qd = robot.q_home_rad.copy(), np.zeros(robot.n)
    dt = 1e-3
    a = 0.5 * limits.a_max_rad_s2 * np.array([1, -1, 1, -1, 1, -1])
    b = 2.0 * limits.a_max_rad_s2
    qdd, sat = prioritised_saturation(a, b, q, qd, dt, limits)
    assert sat.avoidance_scale == 1.0 and 0.0 < sat.task_scale < 1.0 and sat.bound == "acceleration"
    np.testing.assert_allclose(qdd, a + sat.task_scale * b)
    # avoidance alone beyond the box: the task goes, the avoidance keeps its direction
    qdd, sat = prioritised_saturation(4 * a, b, q, qd, dt, limits)
    assert sat.task_scale == 0.0 and sat.avoidance_scale == pytest.approx(0.5)
    np.testing.assert_allclose(qdd, 2 * a)
    # nothing to cut
    qdd, sat = prioritised_saturation(0.1 * a, 0.1 * a, q, qd, dt, limits)
    assert not sat.cut and np.allclose(qdd, 0.2 * a)


def test_speed_limit_binds_and_braking_distance_respected(robot, limits):
    dt = 1e-3
    q = robot.q_home_rad.copy()
    qd = limits.v_max_rad_s.copy()  # at the speed limit: no more acceleration in that direction
    lo, hi, _, bhi = acceleration_box(q, qd, dt, limits)
    assert np.all(hi <= 1e-9)
    # moving toward the upper limit faster than the braking curve allows: full braking
    qd2 = np.zeros(robot.n)
    q2 = q.copy()
    q2[0] = limits.q_max_rad[0] - 0.01
    qd2[0] = 2.0  # sqrt(2 * 60 * 0.01) = 1.1 rad/s < 2
    lo, hi, _, _ = acceleration_box(q2, qd2, dt, limits)
    assert hi[0] == pytest.approx(-limits.a_max_rad_s2[0])
    b = brake_command(q2, qd2, dt, limits)
    assert b[0] == pytest.approx(-limits.a_max_rad_s2[0])


@pytest.mark.parametrize("controller", ["vic", "tj", "vl"])
def test_every_controller_stays_inside_the_limits(robot, limits, controller):
    """A fast obstacle driven at the arm with a stiff law: every tick's command keeps qd within the
    speed limits and qdd within the acceleration limits, for each controller."""
    from app.sim.obstacles import Sinusoid
    from app.sim.simulation import Simulation

    x = robot.tool(robot.kinematics(robot.q_home_rad, np.zeros(6))).x_m
    ball = ObstacleCapsules.make([x + [0.35, 0.0, 0.0]], [x + [0.35, 0.0, 0.0]], 0.06)
    obs = Sinusoid(ball, np.array([-0.35, 0.0, 0.0]), 1.0)
    ctrl = {"vic": VirtualImpedance(VICParams(k_r=1e4, b_r=200.0)), "tj": TransposeJacobian(k_r=1e4, b_r=200.0),
            "vl": VelocityLevel()}[controller]
    task = CartesianImpedance(triangle(x, 0.2, 1.5))
    tick = ControlTick(robot, ctrl, task, RiskParams(obstacle_velocity=True), limits=limits)
    tr = Simulation(tick, obs, 1e-3, robot.q_home_rad).run(2.0).arrays()
    assert np.max(np.abs(tr["qd"]) / limits.v_max_rad_s) <= 1 + 1e-9
    assert np.max(np.abs(tr["qdd"]) / limits.a_max_rad_s2) <= 1 + 1e-9


def test_tighter_limits_win(robot, limits):
    v = np.full(robot.n, np.nan)
    v[2] = 1.0
    t = limits.tighter(v_max_rad_s=v, a_max_rad_s2=np.full(robot.n, 500.0))
    assert t.v_max_rad_s[2] == 1.0 and t.v_max_rad_s[0] == limits.v_max_rad_s[0]
    np.testing.assert_array_equal(t.a_max_rad_s2, limits.a_max_rad_s2)  # 500 is looser: the DH file's stay


# ------------------------------------------------------------------ the fused tick with limits and SSM
def test_fused_tick_with_limits_and_ssm_matches_numpy(robot, limits):
    from tests.test_risk import _scene

    ssm = SSMParams()
    for seed in range(12):
        q, qd, _, obs = _scene(robot, seed, moving=True)
        task = CartesianImpedance(FixedPoint(np.array([0.5, 0.1, 1.0])))
        rp = RiskParams(dbar_C_m=0.5, dbar_self_m=0.2, dbar_J_rad=1.0, obstacle_velocity=True)
        fused = ControlTick(robot, VirtualImpedance(VICParams(sigma_thre=0.02)), task, rp, limits=limits, ssm=ssm)
        plain = ControlTick(robot, VirtualImpedance(VICParams(sigma_thre=0.02)), task, rp, limits=limits, ssm=ssm,
                            backend=Backend.NUMPY)
        assert fused.fused and not plain.fused
        a, b = fused(q, qd, obs, 0.3, 1e-3, 0.7), plain(q, qd, obs, 0.3, 1e-3, 0.7)
        np.testing.assert_allclose(a.qdd_rad_s2, b.qdd_rad_s2, rtol=1e-9, atol=1e-9)
        assert a.out.saturation.task_scale == pytest.approx(b.out.saturation.task_scale, abs=1e-9)
        assert a.ssm.margin_m == pytest.approx(b.ssm.margin_m, abs=1e-12)
        assert a.ssm.scale == pytest.approx(b.ssm.scale, abs=1e-12)


def test_ssm_margin_is_iso_ts_15066_eq1(robot):
    """One bone, one moving link: d - (v_h (T_r + T_s) + v_r T_r + v_r T_s / 2 + C + Z)."""
    rs = RiskSpace(robot)
    q = robot.q_home_rad.copy()
    qd = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    kin = robot.kinematics(q, qd)
    a, b = robot.capsules_world(kin)
    tip = b[-1]
    bone = ObstacleCapsules.make([tip + [0.4, 0.0, 0.0]], [tip + [0.4, 0.0, 0.2]], 0.05,
                                 va_m_s=[[-1.0, 0.0, 0.0]], vb_m_s=[[-0.5, 0.0, 0.0]])
    risk = rs.evaluate(kin, bone, RiskParams())
    tab = rs.table(1)
    p = SSMParams(reaction_s=0.1, uncertainty_m=0.05, band_m=0.2)
    st = ssm_margin(kin, robot, bone, risk.d_cart_m, tab, robot.a_max_rad_s2, p)
    T_s = 0.5 / robot.a_max_rad_s2[0]
    # the tool capsule (last) is the closest; its end point speeds: |omega_z x r|
    x_tool = np.vstack([a[-1], b[-1]])
    v_r = np.max(np.hypot(x_tool[:, 0], x_tool[:, 1]) * 0.5)
    d = risk.d_cart_m[tab.n_obstacle_pairs - 1]
    expect = d - (1.0 * (0.1 + T_s) + v_r * 0.1 + 0.5 * v_r * T_s + 0.05)
    assert st.margin_m <= expect + 1e-12  # other links are farther or slower; the tool sets it here
    assert st.margin_m == pytest.approx(expect, abs=1e-12)
    assert st.scale == pytest.approx(np.clip(expect / 0.2, 0, 1))
    iso = ssm_margin(kin, robot, bone, risk.d_cart_m, tab, robot.a_max_rad_s2, SSMParams(human_speed="iso"))
    assert iso.margin_m < st.margin_m  # 1.6 m/s > the measured 1 m/s


def test_ssm_slows_the_task_as_a_person_closes_in(robot, limits):
    """Closed loop: a person walking at the tool stops the task (scale 0) before the separation is
    lost; with nobody near the task runs at full speed."""
    x = robot.tool(robot.kinematics(robot.q_home_rad, np.zeros(6))).x_m
    task = CartesianImpedance(triangle(x, 0.2, 1.5))
    tick = ControlTick(robot, VirtualImpedance(), task, RiskParams(obstacle_velocity=True), limits=limits, ssm=SSMParams())
    far = ObstacleCapsules.make([x + [3.0, 0, 0]], [x + [3.0, 0, 0.3]], 0.05)
    res = tick(robot.q_home_rad, np.zeros(6), far, 0.0, 1e-3)
    assert res.ssm.scale == 1.0
    near = ObstacleCapsules.make([x + [0.2, 0, 0]], [x + [0.2, 0, 0.3]], 0.05, va_m_s=[[-1.0, 0, 0]], vb_m_s=[[-1.0, 0, 0]])
    res = tick(robot.q_home_rad, np.zeros(6), near, 0.0, 1e-3)
    assert res.ssm.margin_m < 0 and res.ssm.scale == 0.0


# ------------------------------------------------------------------ the three law defects
def test_vl_ignores_the_shoulder_sphere_on_the_joint1_axis(robot):
    """Defect: with an obstacle nearest the shoulder sphere (link1#0, on joint 1's axis) VL took it
    as the closest pair, whose gradient is identically zero (lambda = 1, J+ = 0): it did nothing."""
    caps = robot.capsules
    i_sh = caps.names.index("link1#0")
    assert not caps.movable[i_sh] and not caps.movable[caps.names.index("base_link#0")]
    kin = robot.kinematics(robot.q_home_rad, np.zeros(6))
    a, _ = robot.capsules_world(kin)
    c = a[i_sh]
    ball = ObstacleCapsules.spheres([c + [-0.105, 0.018, 0.151]], 0.03)  # 8.5 cm from the shoulder sphere
    risk = RiskSpace(robot).evaluate(kin, ball, RiskParams())
    tab = RiskSpace(robot).table(1)
    d_sh = risk.d_cart_m[i_sh]
    assert d_sh < risk.closest_distance_m  # the sphere is the nearest geometry ...
    assert np.linalg.norm(risk.closest_grad_d) > 1e-3  # ... but VL uses the nearest movable pair
    numpy_risk = RiskSpace(robot, Backend.NUMPY).evaluate(kin, ball, RiskParams())
    np.testing.assert_allclose(risk.closest_grad_d, numpy_risk.closest_grad_d, atol=1e-12)
    vl = VelocityLevel()
    task = CartesianImpedance(FixedPoint(robot.tool(kin).x_m)).terms(robot, kin, robot.tool(kin), 0.0)
    out = vl.compute(risk, kin, task, 1e-3)
    assert np.linalg.norm(out.qdd_rad_s2) > 1.0  # it moves away
    assert tab.movable[i_sh] == False  # noqa: E712


def test_task_is_continuous_when_a_pair_activates(robot, limits):
    """Defect: the Cartesian task dropped its orientation rows the moment m > 0, so qdd_d jumped
    (3.4 rad/s^2 at ||qd|| ~ 1.2 rad/s) across the activation boundary while Psi ~ 0."""
    x = robot.tool(robot.kinematics(robot.q_home_rad, np.zeros(6))).x_m
    task = CartesianImpedance(triangle(x, 0.2, 1.5))
    tick = ControlTick(robot, VirtualImpedance(), task, RiskParams(), limits=limits)
    q = robot.q_home_rad + np.array([0.05, -0.1, 0.1, 0.05, 0.2, -0.1])
    qd = np.array([0.5, -0.6, 0.4, 0.6, -0.5, 0.5])
    kin = robot.kinematics(q, qd)
    a, b = robot.capsules_world(kin)
    ref = RiskSpace(robot).evaluate(kin, ObstacleCapsules.spheres([b[-1] + [2.0, 0, 0]], 0.05), RiskParams())
    assert ref.m == 0 or np.all(ref.kind != 0)
    # a sphere on the tool's +x side, just outside and just inside the 25 cm buffer: a continuous
    # command changes by O(step); the old switch jumped by ~3 rad/s^2 however small the step
    R_ball, r_tool = 0.05, robot.capsules.radius_m[-1]

    def qdd_at(gap):
        ball = ObstacleCapsules.spheres([b[-1] + [gap + r_tool + R_ball, 0, 0]], R_ball)
        res = tick(q, qd, ball, 0.0, 1e-3)
        return res.qdd_rad_s2, res.risk.m

    (out_a, m_a), (in_a, m_b) = qdd_at(0.25 + 1e-7), qdd_at(0.25 - 1e-7)
    assert m_b == m_a + 1  # the pair did activate
    assert np.abs(in_a - out_a).max() < 1e-3


def test_rows_with_zero_jacobian_do_not_switch_the_orientation_rows(robot):
    """A person next to the pedestal (no joint can change that distance) leaves the task as it is."""
    kin = robot.kinematics(robot.q_home_rad, np.zeros(6))
    ball = ObstacleCapsules.spheres([[0.2, 0.0, 0.3]], 0.05)  # 7 cm from the pedestal
    risk = RiskSpace(robot, Backend.NUMPY).evaluate(kin, ball, RiskParams())
    assert risk.m > 0 and np.allclose(risk.J_r[risk.kind == 0], 0.0)
    assert orientation_weight(risk) == 1.0
    assert K.orientation_weight(risk.r, risk.J_r) == 1.0


def test_drift_is_documented_as_frozen_witness_points():
    import app.risk.space as space

    doc = space.__doc__
    assert "frozen" in doc and "witness" in doc
