"""Risk space (eqs 2-11) against finite differences, for every pair type."""

import numpy as np
import pytest

from app.geometry.capsules import ObstacleCapsules
from app.geometry.coal_reference import coal_capsule_distances
from app.risk.shaping import phi, psi
from app.risk.space import KIND_JOINT_LOWER, KIND_JOINT_UPPER, KIND_OBSTACLE, KIND_SELF, RiskParams, RiskSpace
from app.robot.model import RobotModel

# Large buffers so that every pair type has active rows in random poses.
WIDE = RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4, phi="paper")


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


@pytest.fixture(scope="module")
def rs(robot):
    return RiskSpace(robot)


def _scene(robot, seed, moving=False):
    """A random pose with a few random obstacle capsules (a 'forearm', a 'head', a 'hand')."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.q_min_rad + 0.05, robot.q_max_rad - 0.05)
    qd, qdd = rng.normal(size=6), rng.normal(size=6)
    centre = robot.tool(robot.kinematics(q, np.zeros(6))).x_m
    a = centre + rng.normal(scale=0.25, size=(3, 3))
    b = a + rng.normal(scale=0.15, size=(3, 3))
    b[1] = a[1]  # one sphere
    va, vb = (rng.normal(size=(3, 3)), rng.normal(size=(3, 3))) if moving else (None, None)
    aa, ab = (rng.normal(size=(3, 3)), rng.normal(size=(3, 3))) if moving else (None, None)
    obs = ObstacleCapsules.make(a, b, rng.uniform(0.03, 0.08, size=3), va, vb, aa, ab)
    return q, qd, qdd, obs


def _all_r(rs, robot, q, obs, params):
    """r of every pair (active or not), indexed like RiskState.pair."""
    st = rs.evaluate(robot.kinematics(q, np.zeros(6)), obs, params)
    tab = rs.table(obs.count)
    dbar_c = np.where(tab.is_obstacle, params.dbar_C_m, params.dbar_self_m)
    return np.concatenate([(dbar_c - st.d_cart_m) / dbar_c, (params.dbar_J_rad - st.d_joint_rad) / params.dbar_J_rad])


def _moved(obs: ObstacleCapsules, t: float) -> ObstacleCapsules:
    return ObstacleCapsules.make(
        obs.a_m + obs.va_m_s * t + 0.5 * obs.aa_m_s2 * t * t,
        obs.b_m + obs.vb_m_s * t + 0.5 * obs.ab_m_s2 * t * t,
        obs.radius_m,
    )


def test_every_pair_type_appears(robot, rs):
    kinds = set()
    for seed in range(30):
        q, qd, _, obs = _scene(robot, seed)
        kinds |= set(rs.evaluate(robot.kinematics(q, qd), obs, WIDE).kind.tolist())
    assert kinds == {KIND_OBSTACLE, KIND_SELF, KIND_JOINT_LOWER, KIND_JOINT_UPPER}


def test_J_r_and_J_by_finite_differences(robot, rs):
    """Rows of J_r (eqs 8, 9) and J = J_phi J_r (eq 6) against central differences of r and r_+."""
    h = 1e-6
    checked = {k: 0 for k in range(4)}
    for seed in range(40):
        q, qd, _, obs = _scene(robot, seed)
        st = rs.evaluate(robot.kinematics(q, qd), obs, WIDE)
        rng = np.random.default_rng(seed + 1000)
        for _ in range(2):
            delta = rng.normal(size=6)
            rp = _all_r(rs, robot, q + h * delta, obs, WIDE)[st.pair]
            rm = _all_r(rs, robot, q - h * delta, obs, WIDE)[st.pair]
            ok = (st.kind >= KIND_JOINT_LOWER) | (st.r < 0.999)  # skip rows sitting exactly on contact
            np.testing.assert_allclose((st.J_r @ delta)[ok], ((rp - rm) / (2 * h))[ok], atol=2e-6)
            fd_plus = (phi(rp, "paper")[0] - phi(rm, "paper")[0]) / (2 * h)
            np.testing.assert_allclose((st.J @ delta)[ok], fd_plus[ok], atol=2e-6)
        for k in st.kind:
            checked[int(k)] += 1
    assert min(checked.values()) > 5, checked


def _material_r_plus(robot, rs, q0, qd, qdd, obs, params, t, with_obstacle_motion):
    """r_+ of each active row at t with the witness points frozen as material points of their
    bodies (the assumption under eq 11), the robot on q(t) = q0 + qd t + qdd t^2 / 2."""
    kin0 = robot.kinematics(q0, qd)
    st = rs.evaluate(kin0, obs, params)
    tab = rs.table(obs.count)
    q = q0 + qd * t + 0.5 * qdd * t * t
    kin = robot.kinematics(q, np.zeros(6))
    out = []
    n_cart = tab.n_cart
    for row, pair in enumerate(st.pair):
        if pair >= n_cart:  # joint-limit row: exact distance to the limit
            j = pair - n_cart
            d = q[j] - robot.q_min_rad[j] if j < robot.n else robot.q_max_rad[j - robot.n] - q[j - robot.n]
            dbar = params.dbar_J_rad
        else:
            la, lb = tab.link_a[pair], tab.link_b[pair]
            R0, p0 = kin0.R_world_link, kin0.p_world_link
            xa_link = R0[la].T @ (st.x_robot_m[row] - p0[la])
            xa = kin.R_world_link[la] @ xa_link + kin.p_world_link[la]
            if lb <= robot.n:  # self pair: other witness on a robot link
                xb_link = R0[lb].T @ (st.x_other_m[row] - p0[lb])
                xb = kin.R_world_link[lb] @ xb_link + kin.p_world_link[lb]
            else:
                o = tab.obstacle_index[pair]
                xb = st.x_other_m[row].copy()
                if with_obstacle_motion:
                    s = _param_on(obs.a_m[o], obs.b_m[o], st.x_other_m[row])
                    v = (1 - s) * obs.va_m_s[o] + s * obs.vb_m_s[o]
                    a = (1 - s) * obs.aa_m_s2[o] + s * obs.ab_m_s2[o]
                    xb = xb + v * t + 0.5 * a * t * t
            radii = robot.capsules.radius_m[tab.ia[pair]] + np.concatenate([robot.capsules.radius_m, obs.radius_m])[tab.ib[pair]]
            d = np.linalg.norm(xb - xa) - radii
            dbar = params.dbar_C_m if tab.is_obstacle[pair] else params.dbar_self_m
        out.append((dbar - d) / dbar)
    return phi(np.array(out), params.phi)[0], st


def _second_derivative(f, f0, h):
    """Central second difference with one Richardson step (error O(h^4))."""
    d_h = (f(h) - 2 * f0 + f(-h)) / h**2
    d_h2 = (f(h / 2) - 2 * f0 + f(-h / 2)) / (h / 2) ** 2
    return (4 * d_h2 - d_h) / 3


def _param_on(a, b, x):
    ab = b - a
    L2 = ab @ ab
    return 0.0 if L2 < 1e-18 else float(np.clip((x - a) @ ab / L2, 0.0, 1.0))


@pytest.mark.parametrize("phi_preset", ["paper", "cubic"])
def test_drift_is_Jdot_qdot_by_finite_differences(robot, rs, phi_preset):
    """rdd_+ = J qdd + Jdot qd (eqs 7, 10, 11), with C_j rows having Jdot_r = 0."""
    params = RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4, phi=phi_preset)
    h = 4e-4
    for seed in range(25):
        q, qd, qdd, obs = _scene(robot, seed)
        f0, st = _material_r_plus(robot, rs, q, qd, qdd, obs, params, 0.0, False)
        gp, _ = _material_r_plus(robot, rs, q, qd, qdd, obs, params, 1e-6, False)
        gm, _ = _material_r_plus(robot, rs, q, qd, qdd, obs, params, -1e-6, False)
        second = _second_derivative(lambda t: _material_r_plus(robot, rs, q, qd, qdd, obs, params, t, False)[0], f0, h)
        np.testing.assert_allclose(f0, st.r_plus, atol=1e-12)
        np.testing.assert_allclose(st.r_plus_dot, (gp - gm) / 2e-6, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(st.J @ qdd + st.drift, second, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(st.w, 0.0)


def test_obstacle_motion_enters_rdot_and_drift(robot, rs):
    """The §3.2 extension: rd_+ = J qd + w and rdd_+ = J qdd + drift with the obstacle moving."""
    params = RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4, obstacle_velocity=True)
    h = 4e-4
    for seed in range(25):
        q, qd, qdd, obs = _scene(robot, seed, moving=True)
        f0, st = _material_r_plus(robot, rs, q, qd, qdd, obs, params, 0.0, True)
        gp, _ = _material_r_plus(robot, rs, q, qd, qdd, obs, params, 1e-6, True)
        gm, _ = _material_r_plus(robot, rs, q, qd, qdd, obs, params, -1e-6, True)
        second = _second_derivative(lambda t: _material_r_plus(robot, rs, q, qd, qdd, obs, params, t, True)[0], f0, h)
        np.testing.assert_allclose(st.J @ qd + st.w, st.r_plus_dot, atol=1e-12)
        np.testing.assert_allclose(st.r_plus_dot, (gp - gm) / 2e-6, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(st.J @ qdd + st.drift, second, rtol=1e-5, atol=1e-6)
        if (st.kind == KIND_OBSTACLE).any():
            assert np.abs(st.w[st.kind == KIND_OBSTACLE]).max() > 0


def test_true_second_derivative_where_witness_points_do_not_slide(robot, rs):
    """Ball on the hand's axis beyond the tip: the witnesses are the tip and the ball's centre,
    fixed points, so the risk re-evaluated from scratch along q(t) obeys eq (7) exactly."""
    q0 = robot.q_home_rad
    a, b = robot.capsules_world(robot.kinematics(q0, np.zeros(6)))
    u = (b[-1] - a[-1]) / np.linalg.norm(b[-1] - a[-1])
    obs = ObstacleCapsules.spheres([b[-1] + 0.15 * u], 0.05)
    params = RiskParams(dbar_C_m=0.15)
    qd = np.array([0.3, -0.2, 0.4, 0.1, -0.5, 0.2])
    qdd = np.array([1.0, 0.5, -0.3, 0.2, 0.4, -1.0])
    h = 1e-4

    def rp(t):
        st = rs.evaluate(robot.kinematics(q0 + qd * t + 0.5 * qdd * t * t, qd + qdd * t), obs, params)
        return st.r_plus[st.kind == KIND_OBSTACLE], st

    f0, st = rp(0.0)
    assert f0.size == 1
    fp, fm = rp(h)[0], rp(-h)[0]
    np.testing.assert_allclose(st.r_plus_dot, (fp - fm) / (2 * h), rtol=1e-6)
    np.testing.assert_allclose(st.J @ qdd + st.drift, (fp - 2 * f0 + fm) / h**2, rtol=1e-4)


def test_distances_agree_with_coal(robot, rs):
    for seed in range(40):
        q, qd, _, obs = _scene(robot, seed)
        st = rs.evaluate(robot.kinematics(q, qd), obs, WIDE)
        tab = rs.table(obs.count)
        ra, rb = robot.capsules_world(robot.kinematics(q, qd))
        P0 = np.concatenate([ra, obs.a_m])
        P1 = np.concatenate([rb, obs.b_m])
        R = np.concatenate([robot.capsules.radius_m, obs.radius_m])
        d_coal, _, _ = coal_capsule_distances(P0[tab.ia], P1[tab.ia], R[tab.ia], P0[tab.ib], P1[tab.ib], R[tab.ib])
        np.testing.assert_allclose(st.d_cart_m, d_coal, atol=1e-9)


def test_only_pairs_inside_their_buffer_are_rows(robot, rs):
    for seed in range(20):
        q, qd, _, obs = _scene(robot, seed)
        p = RiskParams(dbar_C_m=0.2, dbar_self_m=0.05, dbar_J_rad=np.deg2rad(10))
        st = rs.evaluate(robot.kinematics(q, qd), obs, p)
        tab = rs.table(obs.count)
        dbar_c = np.where(tab.is_obstacle, p.dbar_C_m, p.dbar_self_m)
        expect_c = np.flatnonzero(st.d_cart_m <= dbar_c)
        expect_j = tab.n_cart + np.flatnonzero(st.d_joint_rad <= p.dbar_J_rad)
        np.testing.assert_array_equal(st.pair, np.concatenate([expect_c, expect_j]))
        assert np.all(st.r >= 0)
        assert st.J.shape == (st.m, 6)


def test_penetration_stays_well_defined(robot, rs):
    q0 = robot.q_home_rad
    x = robot.tool(robot.kinematics(q0, np.zeros(6))).x_m
    obs = ObstacleCapsules.spheres([x], 0.05)  # ball centred on the tool point
    st = rs.evaluate(robot.kinematics(q0, np.ones(6)), obs, RiskParams())
    assert st.min_obstacle_distance_m < 0
    assert np.all(np.isfinite(st.J)) and np.all(np.isfinite(st.drift))
    assert st.r.max() > 1.0  # d <= 0: r >= 1, the risk keeps growing


def test_phi_presets_and_condition_4():
    r = np.linspace(0, 1, 101)
    for preset in ("paper", "cubic"):
        f, d1, d2 = phi(r, preset)
        assert f[0] == 0 and np.all(np.diff(f) > 0)
        h = 1e-6
        np.testing.assert_allclose(d1[1:-1], (phi(r[1:-1] + h, preset)[0] - phi(r[1:-1] - h, preset)[0]) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(d2[1:-1], (phi(r[1:-1] + h, preset)[1] - phi(r[1:-1] - h, preset)[1]) / (2 * h), atol=1e-6)
        assert d1[:5].max() < 1e-2  # sup phi' on [0, delta] small
    assert phi(np.array([1.0]), "cubic")[0][0] == 1.0  # satisfies (4)
    assert phi(np.array([1.0]), "paper")[0][0] == pytest.approx(1 / 3)  # the paper's r^3/3 does not


@pytest.mark.parametrize("preset", ["linear", "smooth"])
def test_psi_is_continuous_monotone_and_bounded_over_sigma(preset):
    s_thre = 0.01
    sig = np.linspace(0, 2 * s_thre, 2001)
    p = psi(sig, s_thre, preset)
    assert p[0] == 0 and p[-1] == 1 and np.all(np.diff(p) >= 0)
    assert psi(np.array([s_thre]), s_thre, preset)[0] == 1.0
    assert np.max(np.abs(np.diff(p))) < 2e-3  # continuous on this grid
    ratio = p[1:] / sig[1:]
    assert ratio.max() <= 1.5 / s_thre + 1e-9  # Psi Sigma^-1 stays finite as sigma -> 0


def test_drift_frozen_witness_error_is_small(robot, rs):
    """The drift is eq (11) with the witness points frozen in their link frames (paper, end of
    §3.2), not the exact second derivative of r_+ when the witness points slide along the
    capsules. Its size: against r_+ re-evaluated from scratch along q(t) (static obstacles), the
    error of J qdd + c on random scenes is nonzero (sliding witnesses) but a small fraction of
    |rdd_+| — measured here: median relative error below 5 %, and where the witness points are
    fixed (the test above) it is zero."""
    params = RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4)
    h = 2e-4
    rel, abs_err = [], []
    for seed in range(25):
        q, qd, qdd, obs = _scene(robot, seed)

        def rp(t):
            st = rs.evaluate(robot.kinematics(q + qd * t + 0.5 * qdd * t * t, qd + qdd * t), obs, params)
            return st

        st0 = rp(0.0)
        keep = st0.kind == KIND_OBSTACLE
        if not keep.any():
            continue
        pairs = st0.pair[keep]

        def f(t):
            st = rp(t)
            idx = {int(p): i for i, p in enumerate(st.pair)}
            if any(int(p) not in idx for p in pairs):
                return None
            return np.array([st.r_plus[idx[int(p)]] for p in pairs])

        fp, f0, fm = f(h), f(0.0), f(-h)
        if fp is None or fm is None:
            continue
        true = (fp - 2 * f0 + fm) / h**2
        model = (st0.J @ qdd + st0.drift)[keep]
        err = np.abs(model - true)
        abs_err.extend(err)
        rel.extend(err / np.maximum(np.abs(true), 1e-3))
    rel = np.array(rel)
    assert rel.size > 20
    assert np.max(abs_err) > 1e-6  # the sliding terms exist: it is not the exact Jdot qd
    assert np.median(rel) < 0.05
