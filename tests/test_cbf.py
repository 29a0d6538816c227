"""The control-barrier safety filter (app.control.cbf, app.control.barriers): barrier rows against
finite differences of the capsule distance, the closed loop against a person walking in, the
joint-limit box, the infeasible-QP fallback, determinism, and its place in params/replay."""

import numpy as np
import pytest

from app.control.barriers import CapsuleBarriers
from app.control.cbf import CBFFilter, CBFParams
from app.control.limits import JointLimits, acceleration_box
from app.errors import ParamError
from app.geometry.capsules import ObstacleCapsules
from app.geometry.distance import segment_distances
from app.risk.space import RiskParams, RiskSpace
from app.robot.model import RobotModel
from app.runtime import params as P
from app.runtime.controllers import ControllerFactory
from app.sim.closed_loop import ClosedLoop

DT = 1e-3


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


def _scene(robot, seed):
    """A random pose and three random moving capsules within reach (a forearm, a head, a hand)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.q_min_rad + 0.1, robot.q_max_rad - 0.1)
    c = rng.uniform([-0.6, -0.6, 0.4], [0.6, 0.6, 1.3], size=(3, 3))
    a, b = c, c + rng.normal(scale=0.15, size=(3, 3))
    va, vb = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    b[1], vb[1] = a[1], va[1]  # a sphere too (one point, one velocity)
    return q, ObstacleCapsules.make(a, b, [0.06, 0.1, 0.04], va, vb)


def _distances(robot, rs, q, obstacles, pairs):
    """Every pair's surface distance at q by the numpy oracle of app.geometry.distance."""
    kin = robot.kinematics(q, np.zeros(robot.n))
    tab = rs.table(obstacles.count)
    ra, rb = robot.capsules_world(kin)
    P0, P1 = np.concatenate([ra, obstacles.a_m]), np.concatenate([rb, obstacles.b_m])
    R = np.concatenate([robot.capsules.radius_m, obstacles.radius_m])
    ia, ib = tab.ia[pairs], tab.ib[pairs]
    return segment_distances(P0[ia], P1[ia], R[ia], P0[ib], P1[ib], R[ib]).d_m


@pytest.mark.parametrize("seed", range(6))
def test_barrier_rows_are_the_distance_gradient(robot, seed):
    """J_d = dd/dq (central differences in every joint) and n̂ᵀ v_obs = dd/dt with the obstacles
    moving at their end-point velocities (q fixed); d equals the risk space's own distances."""
    rs = RiskSpace(robot)
    cb = CapsuleBarriers(robot, rs, 0.05, 0.01)
    q, obs = _scene(robot, seed)
    kin = robot.kinematics(q, np.zeros(robot.n))
    rows = cb.rows(kin, obs)
    assert len(rows) == 3 * 3 + 6  # 3 movable arm capsules x 3 obstacles + the 6 enabled self pairs
    risk = rs.evaluate(kin, obs, RiskParams())
    np.testing.assert_array_equal(rows.d_m, risk.d_cart_m[rows.pair])
    # the compiled rows equal the numpy statement
    ref = cb.rows_numpy(kin, obs)
    np.testing.assert_allclose(rows.J_d, ref.J_d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(rows.dd_obs_m_s, ref.dd_obs_m_s, rtol=0, atol=1e-13)
    h = 1e-6
    fd = np.empty_like(rows.J_d)
    for j in range(robot.n):
        e = np.zeros(robot.n)
        e[j] = h
        fd[:, j] = (_distances(robot, rs, q + e, obs, rows.pair) - _distances(robot, rs, q - e, obs, rows.pair)) / (2 * h)
    np.testing.assert_allclose(rows.J_d, fd, rtol=0, atol=2e-6)
    assert np.abs(rows.J_d).max() > 0.05  # not a trivially zero gradient

    def moved(s):
        return ObstacleCapsules.make(obs.a_m + s * obs.va_m_s, obs.b_m + s * obs.vb_m_s, obs.radius_m)

    fd_t = (_distances(robot, rs, q, moved(h), rows.pair) - _distances(robot, rs, q, moved(-h), rows.pair)) / (2 * h)
    np.testing.assert_allclose(rows.dd_obs_m_s, fd_t, rtol=0, atol=2e-6)
    assert np.all(rows.dd_obs_m_s[~rows.is_obstacle] == 0.0)  # self pairs: nobody moves them but q
    assert np.abs(rows.dd_obs_m_s[rows.is_obstacle]).max() > 0.05


def test_fixed_geometry_has_no_rows(robot):
    """The pedestal and the shoulder sphere on joint 1's axis: no joint moves them, no rows."""
    cb = CapsuleBarriers(robot, RiskSpace(robot), 0.05, 0.01)
    obs = ObstacleCapsules.spheres([[0.3, 0.3, 0.5]], 0.1)
    rows = cb.rows(robot.kinematics(robot.q_home_rad, np.zeros(robot.n)), obs)
    tab = RiskSpace(robot).table(1)
    movable = robot.capsules.movable
    assert [bool(movable[tab.ia[k]]) for k in rows.pair[rows.is_obstacle]] == [True] * int(movable.sum())
    assert len(rows) == int(movable.sum()) + 6  # and every enabled self pair (each has a movable member)


def _walking_torso(v_m_s=1.2, x0=1.6, x_stop=0.65):
    """A torso (vertical capsule, r = 15 cm) walking along -x at v toward the tool, stopping at
    x_stop where it would sink ~9 cm into the arm at its home pose."""
    t_stop = (x0 - x_stop) / v_m_s

    def at(t):
        x = x0 - v_m_s * min(t, t_stop)
        v = np.array([-v_m_s if t < t_stop else 0.0, 0.0, 0.0])
        return ObstacleCapsules.make([[x, 0.0, 0.9]], [[x, 0.0, 1.4]], 0.15, v, v)

    return at


def _closed_loop(robot, limits, obstacles_at, seconds, **changes):
    fac = ControllerFactory(robot, robot.q_home_rad, limits)
    tick = fac.tick_for(P.apply_changes(P.defaults(), {"controller": "cbf", **changes}))
    loop = ClosedLoop(tick, DT, limits.q_min_rad, limits.q_max_rad)
    q, qd, phase, scale = robot.q_home_rad.copy(), np.zeros(robot.n), 0.0, 1.0
    out = {"q": [], "qd": [], "qdd": [], "d": [], "err": [], "box": []}
    for k in range(int(round(seconds / DT))):
        obs = obstacles_at(k * DT)
        lo, hi, _, _ = acceleration_box(q, qd, DT, limits)
        st = loop.step(q, qd, obs, phase, scale)
        d, _, _, err = st.res.summary()
        out["box"].append((lo, hi))
        q, qd, phase, scale = st.q, st.qd, st.phase_s, st.speed_scale
        for key, val in (("q", q), ("qd", qd), ("qdd", st.qdd), ("d", d), ("err", err)):
            out[key].append(val)
    return tick, {k: (v if k == "box" else np.array(v)) for k, v in out.items()}


def test_a_person_walking_in_is_kept_outside_the_margin(robot):
    limits = JointLimits.of_robot(robot)
    walk = _walking_torso()
    home = robot.capsules_world(robot.kinematics(robot.q_home_rad, np.zeros(robot.n)))
    stop = walk(10.0)
    nominal = segment_distances(home[0][4:5], home[1][4:5], robot.capsules.radius_m[4:5], stop.a_m, stop.b_m, stop.radius_m)
    assert nominal.d_m[0] < -0.05  # where the person stops, the arm at home would be deep inside them
    tick, run = _closed_loop(robot, limits, walk, 3.0)
    margin = P.defaults()["cbf_margin_m"]
    assert margin == 0.05
    assert run["d"].min() >= margin - 1e-3  # ḣ >= -α h keeps h >= 0, up to the sampled loop's lag
    assert run["d"][-1] < margin + 0.02  # and it yields only as much as it must (then tracks what it can)
    assert tick.controller.infeasible_ticks == 0
    # inside the joint limits throughout: q, q̇, and every q̈ inside the tick's box
    assert np.all(run["q"] >= limits.q_min_rad) and np.all(run["q"] <= limits.q_max_rad)
    assert np.all(np.abs(run["qd"]) <= limits.v_max_rad_s * (1 + 1e-9))
    for qdd, (lo, hi) in zip(run["qdd"], run["box"]):
        assert np.all(qdd >= lo - 1e-9) and np.all(qdd <= hi + 1e-9)


def test_nobody_near_tracks_the_triangle(robot):
    """With nobody near the filter is the task: the serve/evaluate reference starts at the tool
    (the lead-in onto the triangle, task_lead_in_s) and the error stays below a millimetre."""
    limits = JointLimits.of_robot(robot)
    tick, run = _closed_loop(robot, limits, lambda t: ObstacleCapsules.empty(), 4.5)
    assert run["err"][0] < 1e-6  # no start offset to close (without the lead-in: 11.5 cm)
    steady = run["err"][1000:]
    assert np.sqrt(np.mean(steady**2)) < 1e-3 and steady.max() < 2e-3


def test_two_runs_are_identical(robot):
    limits = JointLimits.of_robot(robot)
    walk = _walking_torso(v_m_s=1.5)
    _, a = _closed_loop(robot, limits, walk, 1.2)
    _, b = _closed_loop(robot, limits, walk, 1.2)
    np.testing.assert_array_equal(a["q"], b["q"])
    np.testing.assert_array_equal(a["qdd"], b["qdd"])


def test_infeasible_qp_falls_back_to_get_no_closer_and_is_counted(robot):
    """A capsule closing on the hand at 30 m/s: no joint speed can meet ḣ >= -α h. The filter
    answers the relaxation (task dropped, the escape rows as J_d q̇ >= 0, the arm's speed
    limits kept), counts it, and the command still moves the hand away."""
    limits = JointLimits.of_robot(robot)
    ctrl = CBFFilter(robot, CBFParams(rate_hz=1.0 / DT), robot.q_home_rad, limits=limits)  # a QP every tick
    q = robot.q_home_rad
    kin = robot.kinematics(q, np.zeros(robot.n))
    tool = robot.tool(kin)
    v = np.array([-30.0, 0.0, 0.0])
    obs = ObstacleCapsules.spheres([tool.x_m + [0.2, 0.0, 0.0]], 0.05, v_m_s=v)
    from app.control.trajectory import FixedPoint

    ref = FixedPoint(tool.x_m + [0.1, 0.0, 0.0]).at(0.0)  # the task pulls the tool toward the capsule
    sol = ctrl.solve(kin, ref, DT, obs)
    assert sol.relaxed
    b = sol.rows.lower_bound(ctrl.params.alpha_1_s)
    Jv = sol.rows.J_d @ sol.qd_cmd_rad_s
    assert np.all(Jv >= np.minimum(b, 0.0) - 1e-6)  # nothing the arm does brings it closer
    assert np.all(np.abs(sol.qd_cmd_rad_s) <= limits.v_max_rad_s * (1 + 1e-6))
    assert np.all(Jv[sol.rows.is_obstacle] > 0.2)  # the arm retreats from it as fast as it can (not a stop)
    assert np.max(np.abs(sol.qd_cmd_rad_s) / limits.v_max_rad_s) > 0.999  # at a joint speed limit
    # counted by compute(), once per tick, and only then
    from app.control.tick import ControlTick
    from app.control.tasks import CartesianImpedance
    from app.control.trajectory import triangle

    task = CartesianImpedance(triangle(tool.x_m, size_m=0.2, edge_time_s=1.5))
    tick = ControlTick(robot, ctrl, task, RiskParams(), limits=limits)
    tick(q, np.zeros(robot.n), obs, 0.0, DT)
    tick(q, np.zeros(robot.n), obs, 0.0, DT)
    assert ctrl.infeasible_ticks == 2
    tick(q, np.zeros(robot.n), ObstacleCapsules.empty(), 0.0, DT)
    assert ctrl.infeasible_ticks == 2


def test_feasible_solution_meets_every_barrier_row(robot):
    limits = JointLimits.of_robot(robot)
    ctrl = CBFFilter(robot, CBFParams(), robot.q_home_rad, limits=limits)
    for seed in range(4):
        q, obs = _scene(robot, seed)
        kin = robot.kinematics(q, np.zeros(robot.n))
        ref = robot.tool(kin)
        from app.control.trajectory import FixedPoint

        sol = ctrl.solve(kin, FixedPoint(ref.x_m + [0.05, 0.05, 0.0]).at(0.0), DT, obs)
        if sol.relaxed:
            continue
        b = sol.rows.lower_bound(ctrl.params.alpha_1_s)
        assert np.all(sol.rows.J_d @ sol.qd_cmd_rad_s >= b - 1e-6)
        assert np.all(np.abs(sol.qd_cmd_rad_s) <= limits.v_max_rad_s * (1 + 1e-6))


def test_cbf_is_a_controller_choice_with_validated_params():
    assert "cbf" in P.CONTROLLERS and "cbf" in P.SPECS["controller"].choices
    assert P.parse_assignments(["controller=cbf", "cbf_alpha=5", "cbf_margin_m=0.1"]) == {
        "controller": "cbf", "cbf_alpha": 5.0, "cbf_margin_m": 0.1}
    for bad in ({"cbf_alpha": -1.0}, {"cbf_margin_m": 2.0}, {"cbf_K": "fast"}):
        with pytest.raises(ParamError):
            P.apply_changes(P.defaults(), bad)
    assert "cbf" in P.describe()["controller"]["choices"]


def test_hold_task_holds_the_home_pose(robot):
    limits = JointLimits.of_robot(robot)
    tick, run = _closed_loop(robot, limits, lambda t: ObstacleCapsules.empty(), 0.5, task="hold")
    np.testing.assert_allclose(run["q"][-1], robot.q_home_rad, atol=1e-9)


def test_record_then_replay_with_cbf_is_bit_for_bit(tmp_path):
    from app.runtime.engine import Engine, EngineConfig
    from app.runtime.replay import replay

    eng = Engine(EngineConfig(rate_hz=500.0, realtime=False, scenario="exp2", source="sim:exp2"), {"controller": "cbf"})
    path = tmp_path / "run.mcap"
    eng.start_recording(path)
    eng.run_ticks(300)
    eng.stop_recording()
    res = replay(path)
    assert res.identical and res.states_compared > 10
    what_if = replay(path, {"controller": "vic"})
    assert what_if.max_state_diff_rad > 0


def test_evaluate_scores_cbf_beside_the_others(tmp_path):
    """The default controller set includes cbf; its rows carry the relaxation counter and the
    summary shows every controller side by side."""
    import json

    from app.evaluate import evaluate, parse_controllers, write_outputs
    from app.sim.motions import builtin_motion

    assert parse_controllers(None) == ["vic", "tj", "vl", "cbf"]
    res = evaluate([builtin_motion("jab_1ms").cut(1.2)], ["vic", "cbf"], "triangle", {}, progress=False)
    paths = write_outputs(res, tmp_path)
    rows = {r["controller"]: r for r in json.loads(paths["json"].read_text())["rows"]}
    assert rows["cbf"]["cbf_infeasible_ticks"] >= 0 and "cbf_infeasible_ticks" not in rows["vic"]
    assert rows["cbf"]["ticks"] == 1201 and rows["cbf"]["collisions"] == 0
    md = paths["md"].read_text()
    side = md[md.index("## Controllers side by side"):]
    for label in ("contacts", "clearance", "tracking error RMS", "speed ratio"):
        assert f"**{label}" in side
    assert "| motion | vic | cbf |" in side
    clr = rows["cbf"]["min_distance_m"]
    assert f"| jab_1ms | {rows['vic']['min_distance_m']:.3f} | {clr:.3f} |" in side


def test_the_qp_runs_at_its_rate_and_holds_the_command_between(robot):
    """cbf_rate_hz = 200 at 1 kHz: a QP on the first tick and every 5th after (counted in ticks),
    the joint-velocity command held in between; the person is still kept outside the margin."""
    limits = JointLimits.of_robot(robot)
    every = int(round(1.0 / (200.0 * DT)))
    tick, run = _closed_loop(robot, limits, _walking_torso(), 1.0, cbf_rate_hz=200.0)
    n = len(run["q"])
    assert tick.controller.solves == -(-n // every)  # ceil: ticks 0, every, 2 every, ...
    assert run["d"].min() >= P.defaults()["cbf_margin_m"] - 2e-3
    _, every_tick = _closed_loop(robot, limits, _walking_torso(), 1.0, cbf_rate_hz=20000.0)  # every tick
    assert not np.array_equal(every_tick["q"], run["q"])  # the hold is real, not a renamed every-tick QP


def test_a_recording_started_between_two_solves_replays_bit_for_bit(tmp_path):
    """The live filter restarts its schedule when a recording starts, so its replay (a fresh
    filter, solving on its first tick) solves on the same ticks."""
    from app.runtime.engine import Engine, EngineConfig
    from app.runtime.replay import replay

    eng = Engine(EngineConfig(rate_hz=1000.0, realtime=False, scenario="exp2", source="sim:exp2"),
                 {"controller": "cbf", "cbf_rate_hz": 200.0})
    eng.run_ticks(7)  # mid-way between two solves
    path = tmp_path / "mid.mcap"
    eng.start_recording(path)
    eng.run_ticks(400)
    eng.stop_recording()
    res = replay(path)
    assert res.identical and res.states_compared > 10


@pytest.mark.parametrize("jump", ["sync", "reset"])
def test_a_state_set_from_outside_drops_the_held_command(jump):
    """The drives' sync (arming) or a reset puts the arm somewhere the held joint-velocity command
    was not solved for: the next tick solves afresh instead of applying it to the new pose."""
    from app.runtime.engine import Engine, EngineConfig

    eng = Engine(EngineConfig(rate_hz=1000.0, realtime=False, scenario="exp2", source="sim:exp2"),
                 {"controller": "cbf", "cbf_rate_hz": 200.0})
    eng.run_ticks(2)  # mid-way between two solves
    ctrl = eng._tick.controller
    before = ctrl.solves
    if jump == "sync":
        eng.sync_to(eng.robot.q_home_rad + 0.1)
    else:
        eng.run_action("reset")
    eng.running = True
    eng.run_ticks(1)
    assert ctrl.solves == before + 1
