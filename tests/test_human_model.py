"""Tests of app.skeleton.human_model (frames -> robot-frame capsules) and app.skeleton.filter
(the alpha-beta-gamma joint tracker).

Tolerances: geometry that involves no filtering (the first frame of a body is passed through
as is) is compared to 1e-12 m; filtered quantities are compared to what the filter can
deliver -- a constant velocity is tracked without steady-state error, so after ~2 s (20 time
constants) the error is below 1e-6 m/s without noise, and with 5 mm of noise the velocity
noise is ~0.04 m/s (module docstring), so 0.1 m/s on a 5-frame average.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from app.errors import ParamError
from app.geometry.capsules import ObstacleCapsules
from app.sim.human import human_joints, joints_to_capsules
from app.skeleton.filter import BodyTrack, FilterParams, SkeletonFilter, gains
from app.skeleton.format import FrameError, parse_frame
from app.skeleton.frame import Body, SkeletonFrame
from app.skeleton.human_model import HumanModel
from app.skeleton.joints import DEFAULT_RADII_M, KINECT_V1_BONES, KINECT_V1_JOINTS, SENSOR_MAPS

V1 = {n: i for i, n in enumerate(KINECT_V1_JOINTS)}


def _frame(bodies, t=0.0, units="m", frame="robot", sensor="kinect_v1") -> SkeletonFrame:
    """``bodies``: list of (id, joints (J,3) in ``units``, states (J,) or None = all tracked)."""
    out = []
    for bid, joints, state in bodies:
        j = np.asarray(joints, float)
        s = np.full(len(j), 2, np.int8) if state is None else np.asarray(state, np.int8)
        out.append(Body(bid, j, s))
    return SkeletonFrame(t, sensor, units, frame, tuple(out))


def _person(x=1.5, y=0.0):
    return human_joints([x, y, 0.0])


def _random_rigid(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.uniform(-2, 2, 3)
    return T


# ------------------------------------------------------------------------------ geometry
def test_one_body_matches_the_simulators_capsules():
    J = _person()
    m = HumanModel()
    o = m.update(_frame([(1, J, None)]), received_s=10.0)
    ref = joints_to_capsules(J)
    assert o is m.obstacles() and o.count == 19
    np.testing.assert_allclose(o.a_m, ref.a_m, atol=1e-12)
    np.testing.assert_allclose(o.b_m, ref.b_m, atol=1e-12)
    np.testing.assert_allclose(o.radius_m, ref.radius_m)
    assert o.labels == ref.labels  # "body1:HipCenter-Spine", ...
    assert np.all(o.va_m_s == 0) and np.all(o.aa_m_s2 == 0)  # first sample: no motion known yet
    o.check_finite()


def test_mm_and_m_frames_give_the_same_capsules():
    J = _person()
    ma, mb = HumanModel(), HumanModel()
    for k in range(10):
        Jk = J + [0.01 * k, 0, 0]
        a = ma.update(_frame([(1, Jk, None)], t=k / 30, units="m"), k / 30)
        b = mb.update(_frame([(1, Jk * 1000.0, None)], t=k / 30, units="mm"), k / 30)
    for f in ("a_m", "b_m", "radius_m", "va_m_s", "vb_m_s", "aa_m_s2", "ab_m_s2"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-9)


def test_camera_frame_is_transformed_into_the_robot_frame():
    rng = np.random.default_rng(3)
    T = _random_rigid(rng)  # robot <- camera
    J_robot = _person()
    J_cam = (J_robot - T[:3, 3]) @ T[:3, :3]  # inverse transform: p_c = R^T (p_r - t)
    m = HumanModel(T_robot_camera=T)
    o = m.update(_frame([(1, J_cam * 1000, None)], units="mm", frame="camera"), 0.0)
    ref = joints_to_capsules(J_robot)
    np.testing.assert_allclose(o.a_m, ref.a_m, atol=1e-9)
    np.testing.assert_allclose(o.b_m, ref.b_m, atol=1e-9)
    # robot-frame frames ignore the extrinsics
    o2 = HumanModel(T_robot_camera=T).update(_frame([(1, J_robot, None)], frame="robot"), 0.0)
    np.testing.assert_allclose(o2.a_m, ref.a_m, atol=1e-12)


def test_camera_frame_without_extrinsics_is_refused():
    m = HumanModel()
    with pytest.raises(FrameError) as ei:
        m.update(_frame([(1, _person(), None)], frame="camera"), 0.0)
    assert ei.value.reason == "frame" and "T_robot_camera" in str(ei.value)
    assert m.status(0.0)["stale"] and m.obstacles().count == 0


def test_velocities_are_rotated_into_the_robot_frame():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 deg about z
    m = HumanModel(T_robot_camera=T)
    v_cam = np.array([0.5, 0.0, 0.0])
    for k in range(60):
        t = k / 30
        o = m.update(_frame([(1, _person() + v_cam * t, None)], t=t, frame="camera"), t)
    np.testing.assert_allclose(o.va_m_s, np.broadcast_to([0.0, 0.5, 0.0], o.va_m_s.shape), atol=1e-6)


def test_inferred_joints_enlarge_the_radius_of_their_bones():
    state = np.full(20, 2)
    state[V1["ElbowLeft"]] = 1
    m = HumanModel(inferred_margin_m=0.07)
    o = m.update(_frame([(4, _person(), state)]), 0.0)
    for lab, r in zip(o.labels, o.radius_m):
        a, b = lab.split(":")[1].split("-")
        cls = next(c for x, y, c in KINECT_V1_BONES if (x, y) == (a, b))
        expect = DEFAULT_RADII_M[cls] + (0.07 if "ElbowLeft" in (a, b) else 0.0)
        assert r == pytest.approx(expect), lab
    assert sum("ElbowLeft" in lab for lab in o.labels) == 2
    # default margin 5 cm
    o = HumanModel().update(_frame([(4, _person(), state)]), 0.0)
    i = o.labels.index("body4:ShoulderLeft-ElbowLeft")
    assert o.radius_m[i] == pytest.approx(DEFAULT_RADII_M["upper_arm"] + 0.05)


def test_bones_with_an_untracked_end_are_dropped():
    state = np.full(20, 2)
    state[V1["WristRight"]] = 0
    state[V1["FootLeft"]] = 0
    m = HumanModel()
    o = m.update(_frame([(2, _person(), state)]), 0.0)
    assert o.count == 19 - 3
    assert "body2:ElbowRight-WristRight" not in o.labels and "body2:WristRight-HandRight" not in o.labels
    assert "body2:AnkleLeft-FootLeft" not in o.labels and "body2:ShoulderRight-ElbowRight" in o.labels
    assert m.status(0.0)["dropped_bones"] == 3
    # nothing tracked at all: no capsules, but the body is still listed
    o = m.update(_frame([(2, _person(), np.zeros(20))], t=0.1), 0.1)
    assert o.count == 0 and m.status(0.1)["bodies"] == [2]


def test_two_bodies_at_once_and_one_leaving():
    m = HumanModel()
    o = m.update(_frame([(3, _person(1.5, 0.5), None), (8, _person(2.0, -0.5), None)]), 0.0)
    assert o.count == 38
    assert o.labels[0] == "body3:HipCenter-Spine" and o.labels[19] == "body8:HipCenter-Spine"
    assert "body8:ElbowLeft-WristLeft" in o.labels
    np.testing.assert_allclose(o.a_m[:19], joints_to_capsules(_person(1.5, 0.5)).a_m, atol=1e-12)
    np.testing.assert_allclose(o.a_m[19:], joints_to_capsules(_person(2.0, -0.5)).a_m, atol=1e-12)
    assert m.status(0.0)["bodies"] == [3, 8] and m.status(0.0)["capsules"] == 38
    o = m.update(_frame([(8, _person(2.0, -0.5), None)], t=0.1), 0.1)
    assert o.count == 19 and all(lab.startswith("body8:") for lab in o.labels)


@pytest.mark.parametrize("sensor, bones", [("kinect_v2", 24), ("azure_kinect", 26)])
def test_other_sensors(sensor, bones):
    sm = SENSOR_MAPS[sensor]
    rng = np.random.default_rng(1)
    J = rng.uniform(-1, 1, (sm.joint_count, 3)) + [2, 0, 1]
    o = HumanModel().update(_frame([(1, J, None)], sensor=sensor), 0.0)
    assert o.count == bones
    np.testing.assert_allclose(o.a_m, J[[a for a, _ in sm.bones]], atol=1e-12)
    assert o.labels[3] == "body1:" + "-".join(sm.joints[i] for i in sm.bones[3])


def test_radii_override():
    m = HumanModel(radii_m={"forearm": 0.09, "head": 0.2})
    o = m.update(_frame([(1, _person(), None)]), 0.0)
    assert o.radius_m[o.labels.index("body1:ElbowLeft-WristLeft")] == 0.09
    assert o.radius_m[o.labels.index("body1:ShoulderCenter-Head")] == 0.2
    assert o.radius_m[o.labels.index("body1:HipLeft-KneeLeft")] == DEFAULT_RADII_M["thigh"]


# ----------------------------------------------------------------------------- filtering
@pytest.mark.parametrize("two_point_init", [True, False])
def test_constant_velocity_gives_matching_end_point_velocities(two_point_init):
    v = np.array([-0.8, 0.3, 0.1])  # walking toward the robot
    m = HumanModel(two_point_init=two_point_init)
    for k in range(61):  # 2 s at 30 Hz (20 filter time constants)
        t = k / 30
        o = m.update(_frame([(1, _person() + v * t, None)], t=t), t)
    np.testing.assert_allclose(o.va_m_s, np.broadcast_to(v, o.va_m_s.shape), atol=1e-6)
    np.testing.assert_allclose(o.vb_m_s, np.broadcast_to(v, o.vb_m_s.shape), atol=1e-6)
    np.testing.assert_allclose(o.aa_m_s2, 0.0, atol=1e-4)
    # no lag: the capsules are where the person is now
    np.testing.assert_allclose(o.a_m, joints_to_capsules(_person() + v * 2.0).a_m, atol=1e-6)


def test_velocity_with_noise_and_irregular_sampling():
    rng = np.random.default_rng(7)
    v = np.array([0.5, -0.4, 0.0])
    m = HumanModel()
    t, est = 0.0, []
    for k in range(150):
        t += rng.uniform(0.02, 0.05)  # 20-50 Hz, jittery
        J = _person() + v * t + rng.normal(0, 0.005, (20, 3))
        o = m.update(_frame([(1, J, None)], t=t), t)
        if k >= 145:
            est.append(o.va_m_s.mean(axis=0))
    np.testing.assert_allclose(np.mean(est, axis=0), v, atol=0.1)


def test_jitter_is_reduced():
    rng = np.random.default_rng(11)
    sigma = 0.01
    m = HumanModel()
    raw, filt = [], []
    i = KINECT_V1_BONES.index(("ElbowLeft", "WristLeft", "forearm"))
    for k in range(300):
        t = k / 30
        J = _person() + rng.normal(0, sigma, (20, 3))
        o = m.update(_frame([(1, J, None)], t=t), t)
        if k >= 30:
            raw.append(J[V1["ElbowLeft"]])
            filt.append(o.a_m[i])
    s_raw, s_filt = np.std(raw, axis=0), np.std(filt, axis=0)
    assert np.all(s_filt < 0.85 * s_raw), (s_raw, s_filt)
    assert np.all(np.isfinite(filt))


def test_order_2_tracker_is_quieter_and_reports_no_acceleration():
    rng = np.random.default_rng(2)
    outs = {}
    for order in (2, 3):
        f = SkeletonFilter(FilterParams(order=order))
        vs = []
        for k in range(300):
            x, v, a = f.update(1, k / 30, rng.normal(0, 0.005, (1, 3)))
            vs.append(v[0])
        outs[order] = np.std(vs[30:])
        if order == 2:
            assert np.all(a == 0)
    assert outs[2] < outs[3]


def test_gains_are_critically_damped_and_finite_for_tiny_and_huge_dt():
    for dt, tau in ((1 / 30, 0.1), (0.01, 0.05), (0.2, 0.1)):
        g, hd, kd = gains(np.array([dt]), tau)
        F = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
        K = np.array([g[0], hd[0], kd[0]])
        A = (np.eye(3) - np.outer(K, [1, 0, 0])) @ F
        # triple pole at theta (a triple root is only determined to ~eps^(1/3))
        np.testing.assert_allclose(np.abs(np.linalg.eigvals(A)), np.exp(-dt / tau), atol=1e-4)
    g, hd, kd = gains(np.array([1e-12, 1e3]), 0.1)
    assert np.all(np.isfinite([g, hd, kd])) and g[0] < 1e-9 and g[1] == pytest.approx(1.0)


def test_filter_handles_duplicate_backwards_and_gap_timestamps():
    tr = BodyTrack(1, FilterParams())
    for k in range(30):
        tr.update(k / 30, np.array([[k / 30, 0.0, 0.0]]))  # 1 m/s
    x, v, _ = tr.state()
    assert v[0, 0] == pytest.approx(1.0, abs=1e-6)
    tr.update(29 / 30, np.array([[5.0, 5.0, 5.0]]))  # duplicate time: ignored
    np.testing.assert_array_equal(tr.state()[0], x)
    tr.update(0.5, np.array([[2.0, 0.0, 0.0]]))  # backwards in time: restart there
    x2, v2, a2 = tr.state()
    assert x2[0, 0] == 2.0 and np.all(v2 == 0) and np.all(a2 == 0)
    tr.update(0.5 + 1 / 30, np.array([[2.0 + 1 / 30, 0.0, 0.0]]))  # two-point init
    assert tr.state()[1][0, 0] == pytest.approx(1.0)
    tr.update(100.0, np.array([[-3.0, 0.0, 0.0]]))  # a long gap: restart, no stale velocity
    x3, v3, _ = tr.state()
    assert x3[0, 0] == -3.0 and np.all(v3 == 0)
    for t in (100.0 + 1e-12, 100.0 + 2e-12, 1e9):  # tiny dt, then a huge one
        tr.update(t, np.array([[1.0, 2.0, 3.0]]))
        assert all(np.all(np.isfinite(s)) for s in tr.state())


def test_body_reappearing_after_a_gap_starts_fresh():
    m = HumanModel()
    for k in range(30):
        t = k / 30
        o = m.update(_frame([(5, _person() + [t, 0, 0], None)], t=t), t)
    assert o.va_m_s[0, 0] == pytest.approx(1.0, abs=1e-3)
    o = m.update(_frame([], t=1.0), 1.0)  # gone
    assert o.count == 0
    o = m.update(_frame([(5, _person(3.0), None)], t=2.0), 2.0)  # back after 1 s, elsewhere
    assert np.all(o.va_m_s == 0)
    np.testing.assert_allclose(o.a_m, joints_to_capsules(_person(3.0)).a_m, atol=1e-12)


def test_untracked_joints_are_not_filtered_with_garbage():
    state = np.full(20, 2)
    m = HumanModel()
    for k in range(20):
        t = k / 30
        st = state.copy()
        J = _person()
        if 5 <= k < 10:
            st[V1["HandLeft"]] = 0
            J[V1["HandLeft"]] = 0.0  # what Kinect sends for lost joints
        o = m.update(_frame([(1, J, st)], t=t), t)
    i = o.labels.index("body1:WristLeft-HandLeft")
    np.testing.assert_allclose(o.b_m[i], _person()[V1["HandLeft"]], atol=1e-9)
    assert np.all(np.abs(o.vb_m_s[i]) < 1e-9)


def test_filter_params_are_validated():
    for kw, field in (
        ({"tau_s": 0.0}, "tau_s"), ({"tau_s": float("nan")}, "tau_s"), ({"tau_s": "0.1"}, "tau_s"),
        ({"reset_after_s": -1}, "reset_after_s"), ({"order": 4}, "order"), ({"order": True}, "order"),
        ({"two_point_init": 1}, "two_point_init"),
    ):
        with pytest.raises(ParamError) as ei:
            FilterParams(**kw)
        assert ei.value.field == field


# ---------------------------------------------------------------------- snapshot, status
def test_snapshot_is_a_new_object_only_when_it_changes():
    m = HumanModel()
    e = m.obstacles()
    assert isinstance(e, ObstacleCapsules) and e.count == 0
    assert m.update(_frame([], t=0.0), 0.0) is e  # still empty: same object
    f = _frame([(1, _person(), None)], t=0.1)
    o1 = m.update(f, 0.1)
    assert o1 is not e and o1.count == 19
    o2 = m.update(f, 0.2)  # same frame again (dt = 0: a duplicate) -> nothing changed
    assert o2 is o1
    o3 = m.update(_frame([(1, _person() + [0.01, 0, 0], None)], t=0.2), 0.3)
    assert o3 is not o1 and o1.a_m[0, 0] == pytest.approx(_person()[0, 0])  # old snapshot untouched
    o4 = m.update(_frame([], t=0.3), 0.4)
    assert o4.count == 0 and o4 is not o3


def test_staleness_transitions():
    m = HumanModel(stale_after_s=0.2)
    s = m.status(100.0)
    assert s["stale"] and s["frame_age_s"] is None and s["last_sensor"] is None and m.is_stale(100.0)
    m.update(_frame([(1, _person(), None)], t=5.0), received_s=100.0)
    s = m.status(100.15)
    assert not s["stale"] and s["frame_age_s"] == pytest.approx(0.15) and not m.is_stale(100.15)
    assert s["bodies"] == [1] and s["capsules"] == 19 and s["last_sensor"] == "kinect_v1" and s["frames"] == 1
    s = m.status(100.25)
    assert s["stale"] and m.is_stale(100.25)
    assert m.obstacles().count == 19  # obstacles are kept; acting on "stale" is the caller's job
    m.update(_frame([], t=5.3), received_s=100.3)  # an empty frame still means the sensor is alive
    s = m.status(100.35)
    assert not s["stale"] and s["bodies"] == [] and s["capsules"] == 0
    assert m.status(99.0)["frame_age_s"] == 0.0  # clock skew: clamped
    m.reset()
    assert m.status(100.35)["stale"] and m.obstacles().count == 0


def test_constructor_params_are_validated():
    bad = [
        ({"T_robot_camera": np.eye(3)}, "T_robot_camera"),
        ({"T_robot_camera": np.diag([2.0, 1, 1, 1])}, "T_robot_camera"),
        ({"radii_m": {"tail": 0.1}}, "radii_m['tail']"),
        ({"radii_m": {"hand": -0.1}}, "radii_m['hand']"),
        ({"radii_m": [0.1]}, "radii_m"),
        ({"inferred_margin_m": -0.01}, "inferred_margin_m"),
        ({"inferred_margin_m": float("inf")}, "inferred_margin_m"),
        ({"stale_after_s": 0}, "stale_after_s"),
        ({"tau_s": -1}, "tau_s"),
        ({"filter_order": 1}, "order"),
    ]
    for kw, field in bad:
        with pytest.raises(ParamError) as ei:
            HumanModel(**kw)
        assert ei.value.field == field and field in str(ei.value)
    with pytest.raises(ParamError, match="tail.*valid: torso"):
        HumanModel(radii_m={"tail": 0.1})
    m = HumanModel()
    with pytest.raises(ParamError):
        m.update(_frame([]), float("nan"))


def test_parsed_frames_feed_the_model():
    J = _person() * 1000
    wire = {
        "schema": "skel/1", "t": 1.0, "sensor": "kinect_v1", "units": "mm", "frame": "robot",
        "bodies": [{"id": 9, "joints": [[*p, 2] for p in J.tolist()]}],
    }
    o = HumanModel().update(parse_frame(wire), 0.0)
    assert o.count == 19 and o.labels[0] == "body9:HipCenter-Spine"


def test_reader_never_sees_a_partial_snapshot():
    m = HumanModel()
    stop = threading.Event()
    problems = []

    def reader():
        while not stop.is_set():
            o = m.obstacles()
            n = o.count
            if not (o.a_m.shape == (n, 3) == o.vb_m_s.shape == o.ab_m_s2.shape and len(o.labels) == n):
                problems.append(n)

    th = threading.Thread(target=reader)
    th.start()
    try:
        for k in range(300):
            bodies = [(i, _person(1.0 + i, 0.0) + [0.001 * k, 0, 0], None) for i in range(k % 4)]
            m.update(_frame(bodies, t=k / 30), k / 30)
    finally:
        stop.set()
        th.join()
    assert not problems
