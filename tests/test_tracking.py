"""Issue 13, task tracking: the Cartesian task of ``serve``/``evaluate`` follows the Exp-1 triangle
(lead-in, feed-forward, position first, posture in the null space), comes back after a person
leaves, and the paper's task (``riskspace reproduce``) is the one it always was."""

from __future__ import annotations

import numpy as np
import pytest

from app.backend import Backend
from app.control.impedance import VICParams, VirtualImpedance
from app.control.limits import JointLimits
from app.control.tasks import CartesianImpedance, dls_inverse
from app.control.tick import ControlTick
from app.control.trajectory import FixedPoint, LeadIn, triangle
from app.errors import ParamError
from app.geometry.capsules import ObstacleCapsules
from app.risk.space import RiskParams
from app.robot.model import RobotModel
from app.runtime import params as P
from app.runtime.controllers import ControllerFactory
from app.sim.closed_loop import ClosedLoop
from app.sim.scenarios import min_jerk

DT_S = 1e-3
PAPER_TASK = {"K_x": 10.0, "B_x": 6.3246, "task_lead_in_s": 0.0, "W_ori": 1.0, "K_null": 0.0}


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


@pytest.fixture(scope="module")
def x_home(robot):
    return robot.tool(robot.kinematics(robot.q_home_rad, np.zeros(robot.n))).x_m


# ------------------------------------------------------------------------------ the lead-in
def test_lead_in_starts_at_the_tool_at_rest_and_joins_the_triangle_c2(x_home):
    tri = triangle(x_home, 0.2, 1.5)
    lead = LeadIn(tri, x_home, 1.5)
    r0 = lead.at(0.0)
    np.testing.assert_allclose(r0.x_m, x_home, atol=1e-15)
    np.testing.assert_allclose(r0.xd_m_s, 0.0, atol=1e-15)
    np.testing.assert_allclose(r0.xdd_m_s2, 0.0, atol=1e-15)
    assert np.linalg.norm(tri.at(0.0).x_m - x_home) > 0.1  # the bare triangle starts 11.5 cm away
    for t in (1.5, 1.5 + 1e-9, 2.2, 7.0):  # from lead_s on: the triangle itself, on its own clock
        a, b = lead.at(t), tri.at(t)
        for f in ("x_m", "xd_m_s", "xdd_m_s2"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-9)
    # the derivatives are the derivatives (central differences), across the join too
    h = 1e-5
    for t in np.linspace(0.01, 1.49, 23):
        p, m = lead.at(t + h), lead.at(t - h)
        np.testing.assert_allclose((p.x_m - m.x_m) / (2 * h), lead.at(t).xd_m_s, atol=1e-7)
        np.testing.assert_allclose((p.xd_m_s - m.xd_m_s) / (2 * h), lead.at(t).xdd_m_s2, atol=1e-5)
    below, above = lead.at(1.5 - 1e-7), lead.at(1.5 + 1e-7)
    np.testing.assert_allclose(below.xdd_m_s2, above.xdd_m_s2, atol=1e-4)  # C2 at the join


@pytest.mark.parametrize("kw", [{"x_start_m": [0.0, 1.0]}, {"x_start_m": [np.nan, 0, 0]}, {"lead_s": 0.0},
                                {"lead_s": float("inf")}])
def test_lead_in_rejects_bad_input(kw):
    args = {"trajectory": FixedPoint(np.zeros(3)), "x_start_m": np.zeros(3), "lead_s": 1.0, **kw}
    with pytest.raises(ParamError):
        LeadIn(**args)


# ------------------------------------------------------------------------------ the task's terms
def _scene(robot, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.q_min_rad * 0.8, robot.q_max_rad * 0.8)
    qd = rng.uniform(-1.0, 1.0, robot.n)
    return q, qd


def test_position_first_and_posture_compiled_match_the_oracle(robot):
    q_post = robot.q_home_rad
    for seed in range(20):
        q, qd = _scene(robot, seed)
        kin = robot.kinematics(q, qd)
        tool, tool_np = robot.tool(kin), robot.tool_numpy(kin)
        for W, K in ((1.0, 0.0), (0.0, 6.25), (0.3, 40.0)):
            task = CartesianImpedance(LeadIn(triangle(tool.x_m + 0.03), tool.x_m, 1.5), K_x=50.0, B_x=14.1421,
                                      W_ori=W, K_null=K, q_posture_rad=q_post)
            a = task.terms(robot, kin, tool, 0.7, 0.6)
            b = task.terms_numpy(robot, kin, tool_np, 0.7, 0.6)
            np.testing.assert_allclose(a.qdd_o, b.qdd_o, rtol=1e-10, atol=1e-10)


def test_position_first_leaves_the_position_rows_exact_and_the_posture_in_the_null_space(robot):
    """W_ori = 0: J_v qdd_o = the Cartesian demand (up to the DLS damping); K_null acts only in
    the position Jacobian's null space (it does not change J_v qdd_o)."""
    q, qd = np.array([0.2, 0.8, -0.3, 1.1, 0.4, 0.2]), np.array([0.1, -0.2, 0.3, 0.0, 0.2, -0.1])
    kin = robot.kinematics(q, qd)
    tool = robot.tool_numpy(kin)
    ref = FixedPoint(tool.x_m + np.array([0.02, -0.01, 0.03]))
    base = CartesianImpedance(ref, K_x=50.0, B_x=14.1421, W_ori=0.0, dls_damping=1e-6)
    post = CartesianImpedance(ref, K_x=50.0, B_x=14.1421, W_ori=0.0, dls_damping=1e-6, K_null=25.0,
                              q_posture_rad=q + 0.3)
    Jv = tool.J_x[:3]
    e, ed = tool.x_m - ref.x_m, Jv @ qd
    want = -50.0 * e - 14.1421 * ed - tool.a_drift_m_s2
    for task in (base, post):
        qdd = task.terms(robot, kin, robot.tool(kin), 0.0).qdd_o
        np.testing.assert_allclose(Jv @ qdd, want, atol=1e-8)
    diff = post.terms(robot, kin, robot.tool(kin), 0.0).qdd_o - base.terms(robot, kin, robot.tool(kin), 0.0).qdd_o
    assert np.linalg.norm(diff) > 1.0  # the posture does act ...
    np.testing.assert_allclose(Jv @ diff, 0.0, atol=1e-8)  # ... in the null space only


def test_fused_tick_matches_numpy_tick_with_the_serve_task(robot):
    p = P.defaults()
    for seed in range(8):
        q, qd = _scene(robot, 100 + seed)
        kin = robot.kinematics(q, qd)
        x = robot.tool(kin).x_m
        obs = ObstacleCapsules.spheres([x + np.array([0.12, 0.05, 0.0])], 0.05, v_m_s=[[-0.3, 0.0, 0.1]])
        task = CartesianImpedance(LeadIn(triangle(x), x + 0.02, 1.5), K_x=p["K_x"], B_x=p["B_x"], W_ori=p["W_ori"],
                                  K_null=p["K_null"], q_posture_rad=robot.q_home_rad)
        rp = RiskParams(dbar_C_m=0.25, obstacle_velocity=True)
        fused = ControlTick(robot, VirtualImpedance(VICParams()), task, rp)
        plain = ControlTick(robot, VirtualImpedance(VICParams()), task, rp, backend=Backend.NUMPY)
        a, b = fused(q, qd, obs, 0.4, DT_S), plain(q, qd, obs, 0.4, DT_S)
        np.testing.assert_allclose(a.qdd_rad_s2, b.qdd_rad_s2, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.task.qdd_o, b.task.qdd_o, rtol=1e-10, atol=1e-10)


def test_the_paper_task_is_unchanged(robot):
    """CartesianImpedance's own defaults are the paper's (32): W_ori = 1, no posture. Oracle: the
    formula written out here, independent of the implementation."""
    task = CartesianImpedance(triangle(np.array([0.5, 0.0, 1.0])))
    assert (task.K_x, task.B_x, task.W_ori, task.K_null, task.q_posture_rad) == (10.0, 6.3246, 1.0, 0.0, None)
    for seed in range(10):
        q, qd = _scene(robot, 200 + seed)
        kin = robot.kinematics(q, qd)
        tool = robot.tool_numpy(kin)
        for beta in (1.0, 0.4):
            ref = task.trajectory.at(0.9)
            Jv = tool.J_x[:3]
            acc = ref.xdd_m_s2 - 10.0 * (tool.x_m - ref.x_m) - 6.3246 * (Jv @ qd - ref.xd_m_s) - tool.a_drift_m_s2
            Jt = np.vstack([Jv, beta * tool.J_x[3:]])
            rhs = np.concatenate([acc, beta * (-5.0 * tool.omega_rad_s - tool.alpha_drift_rad_s2)])
            Jinv = dls_inverse(Jt, 0.02)
            want = Jinv @ rhs + (np.eye(robot.n) - Jinv @ Jt) @ (-5.0 * qd)
            np.testing.assert_allclose(task.terms(robot, kin, robot.tool(kin), 0.9, beta).qdd_o, want, rtol=1e-10,
                                       atol=1e-10)


def test_bad_task_gains_are_refused():
    for kw in ({"W_ori": 1.5}, {"W_ori": -0.1}, {"K_null": -1.0}, {"q_posture_rad": [np.nan] * 6}):
        with pytest.raises(ParamError):
            CartesianImpedance(FixedPoint(np.zeros(3)), **kw)
    with pytest.raises(ParamError):
        P.apply_changes(P.defaults(), {"W_ori": 2})
    with pytest.raises(ParamError):
        P.apply_changes(P.defaults(), {"task_lead_in_s": -1})


# ------------------------------------------------------------------------------ closed loops
def _loop(robot, limits, changes, duration_s, obstacles_at=None):
    """The engine's tick (ControllerFactory from the parameters) in the closed loop; returns the
    tracking error, the obstacle distance, and the commands per tick."""
    p = P.apply_changes(P.defaults(), changes)
    tick = ControllerFactory(robot, robot.q_home_rad.copy(), limits).tick_for(p)
    loop = ClosedLoop(tick, DT_S, limits.q_min_rad, limits.q_max_rad)
    q, qd, phase, scale = robot.q_home_rad.copy(), np.zeros(robot.n), 0.0, 1.0
    n = int(round(duration_s / DT_S))
    err, dist = np.empty(n), np.empty(n)
    qs, qds, qdds = [], [], []
    none = ObstacleCapsules.empty()
    for k in range(n):
        obs = none if obstacles_at is None else obstacles_at(k * DT_S)
        st = loop.step(q, qd, obs, phase, scale)
        q, qd, phase, scale = st.q, st.qd, st.phase_s, st.speed_scale
        s = st.res.summary()
        err[k], dist[k] = s[3], s[0]
        qs.append(q), qds.append(qd), qdds.append(st.qdd)
    return err, dist, np.array(qs), np.array(qds), np.array(qdds), p


def _within_limits(limits, qs, qds, qdds):
    tol = 1e-9
    assert np.all(qs >= limits.q_min_rad - tol) and np.all(qs <= limits.q_max_rad + tol)
    assert np.all(np.abs(qds) <= limits.v_max_rad_s + tol)
    assert np.all(np.abs(qdds) <= limits.a_max_rad_s2 + tol)


def test_nobody_near_the_default_task_tracks_the_triangle_within_5_mm(robot):
    """Two full triangle cycles from the home pose at rest, nobody near: RMS <= 5 mm over the
    whole run (lead-in included), every command inside the arm's limits. The paper's task (the
    bare triangle at K_x = 10) on the same loop does not: its first vertex is 11.5 cm away."""
    limits = JointLimits.of_robot(robot)
    err, _, qs, qds, qdds, _ = _loop(robot, limits, {}, 9.0)
    rms = float(np.sqrt(np.mean(err**2)))
    assert rms <= 0.005, rms
    _within_limits(limits, qs, qds, qdds)
    np.testing.assert_allclose(qs[4499], qs[8999], atol=1e-3)  # cyclic: the posture does not drift per cycle
    paper_err = _loop(robot, limits, PAPER_TASK, 9.0)[0]
    assert np.sqrt(np.mean(paper_err**2)) > 0.015  # the start offset alone (24 mm measured)


def _ball_in_and_out(x_home, t_in=2.0, t_out=5.0, move=1.0):
    near = x_home + np.array([0.10, -0.12, -0.05])
    far = near + np.array([0.8, -0.8, 0.0])

    def at(t):
        s = min_jerk((t - t_in) / move) - min_jerk((t - t_out) / move)
        h = 1e-4
        sd = (min_jerk((t + h - t_in) / move) - min_jerk((t + h - t_out) / move) - s) / h
        return ObstacleCapsules.spheres([far + s * (near - far)], 0.05, v_m_s=[sd * (near - far)])

    return at


def test_task_error_is_back_below_1_cm_within_1_s_of_the_person_leaving_the_buffer(robot, x_home):
    """A ball moves onto the tool's path (2 s), stays, and withdraws (5 s): the avoidance pushes
    the tool off by more than 5 cm; from 1 s after the ball has left d_C for good, the task error
    stays below 1 cm. The paper's K_x = 10 does not come back in time."""
    limits = JointLimits.of_robot(robot)
    err, dist, qs, qds, qdds, p = _loop(robot, limits, {}, 8.0, _ball_in_and_out(x_home))
    inside = np.flatnonzero(dist <= p["dbar_C_m"])
    assert inside.size > 0 and err.max() > 0.05  # it did enter and did push the tool off
    assert dist.min() > 0.0
    _within_limits(limits, qs, qds, qdds)
    k_leave = inside[-1] + 1
    k_back = k_leave + int(round(1.0 / DT_S))
    assert k_back < err.size - 500
    assert err[k_back:].max() < 0.01, (err[k_back:].max(), k_leave * DT_S)
    paper = _loop(robot, limits, PAPER_TASK, 8.0, _ball_in_and_out(x_home))
    k_leave_p = np.flatnonzero(paper[1] <= p["dbar_C_m"])[-1] + 1
    assert paper[0][k_leave_p + 1000:].max() > 0.01


# ------------------------------------------------------------------------------ the trade-off figure
def test_tradeoff_aggregate_pools_the_avoidable_motions_a_person_enters():
    from app.sim import tradeoff as T

    rows = [{"setting": "K50", "controller": "vic", "motion": m, "tracking_rms_m": e, "clearance_m": d, "contacts": c}
            for m, e, d, c in (("a", 0.3, 0.20, 0), ("b", 0.4, 0.10, 1), ("never", 9.0, -1.0, 5),
                               (T.FREE_MOTION, 0.001, 0.7, 0))]
    agg = T.aggregate(rows, {"a": True, "b": True, "never": False, T.FREE_MOTION: True})["vic"]["K50"]
    assert agg["motions"] == ["a", "b"]
    assert agg["tracking_rms_m"] == pytest.approx(np.sqrt((0.09 + 0.16) / 2))
    assert (agg["clearance_min_m"], agg["contacts"], agg["free_rms_m"]) == (0.10, 1, 0.001)
    assert agg["clearance_mean_m"] == pytest.approx(0.15)


def test_tradeoff_cli_writes_json_md_png(tmp_path, capsys):
    import json

    from app.sim import tradeoff as T

    assert T.main(["--out", str(tmp_path), "--only", "walk_in_stop,stand_far", "--cut", "0.5", "--controllers", "vic",
                   "--settings", "K50", "--quiet"]) == 0
    doc = json.loads((tmp_path / "tradeoff.json").read_text())
    assert {r["motion"] for r in doc["rows"]} == {"walk_in_stop", "stand_far"}
    assert doc["settings"]["K50"]["K_x"] == 50.0
    assert "| vic | K50 |" in (tmp_path / "tradeoff.md").read_text()
    assert (tmp_path / "tradeoff.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert T.main(["--out", str(tmp_path), "--settings", "nope"]) == 2
    assert "unknown setting" in capsys.readouterr().err


def test_tradeoff_merge_replaces_what_runs_again(tmp_path):
    """--merge of a file that already holds a controller x setting, with that pair run again,
    keeps one set of rows (the pooled numbers and contacts are not counted twice)."""
    import json

    from app.sim import tradeoff as T

    args = ["--only", "walk_in_stop,stand_far", "--cut", "0.3", "--controllers", "vic", "--settings", "K50", "--quiet"]
    first, again = tmp_path / "a", tmp_path / "b"
    assert T.main(["--out", str(first), *args]) == 0
    assert T.main(["--out", str(again), "--merge", str(first / "tradeoff.json"), *args]) == 0
    a, b = (json.loads((d / "tradeoff.json").read_text()) for d in (first, again))
    assert len(b["rows"]) == len(a["rows"]) and b["aggregate"] == a["aggregate"]
