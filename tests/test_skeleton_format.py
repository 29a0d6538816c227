"""Tests of app.skeleton.format (strict skel/1 parsing, serialisation, reject counter) and the
joint maps of app.skeleton.joints."""

from __future__ import annotations

import copy
import json
import threading

import numpy as np
import pytest

from app.errors import RiskspaceError
from app.skeleton.flood import standing_pose
from app.skeleton.format import (
    MAX_BODIES,
    MAX_DATAGRAM_BYTES,
    MAX_FRAME_BYTES,
    REASONS,
    FrameError,
    RejectCounter,
    frame_to_bytes,
    parse_frame,
)
from app.skeleton.frame import SENSORS, SkeletonFrame
from app.skeleton.joints import (
    DEFAULT_RADII_M,
    JOINT_COUNTS,
    KINECT_V1_BONES,
    KINECT_V1_JOINTS,
    SENSOR_MAPS,
)


def _frame(sensor="kinect_v1", units="m", bodies=((1, 2),), frame="camera", t=1.5) -> dict:
    """A valid wire frame; ``bodies``: (id, state for every joint): standing people (a plausible
    body size) 2.5 m in front of the camera, with a few cm of Kinect-like noise."""
    n = JOINT_COUNTS[sensor]
    s = 1000.0 if units == "mm" else 1.0
    rng = np.random.default_rng(0)
    out = []
    for k, (bid, state) in enumerate(bodies):
        xyz = (standing_pose(sensor, (0.6 * k - 1.0, -1.0, 2.5)) + rng.normal(0.0, 0.02, (n, 3))) * s
        out.append({"id": bid, "joints": [[float(x), float(y), float(z), state] for x, y, z in xyz]})
    return {"schema": "skel/1", "t": t, "sensor": sensor, "units": units, "frame": frame, "bodies": out}


def _reject(data, reason: str, *in_message: str) -> FrameError:
    with pytest.raises(FrameError) as ei:
        parse_frame(data)
    err = ei.value
    assert err.reason == reason, (err.reason, str(err))
    assert isinstance(err, RiskspaceError)
    for s in in_message:
        assert s in str(err), (s, str(err))
    return err


# --------------------------------------------------------------------------- valid input
@pytest.mark.parametrize("sensor", SENSORS)
@pytest.mark.parametrize("units", ["m", "mm"])
def test_valid_frames_parse_from_bytes_str_and_dict(sensor, units):
    d = _frame(sensor, units, bodies=((1, 2), (7, 1)))
    for data in (json.dumps(d).encode(), json.dumps(d), d):
        f = parse_frame(data)
        assert isinstance(f, SkeletonFrame)
        assert (f.sensor, f.units, f.frame, f.t_s) == (sensor, units, "camera", 1.5)
        assert [b.id for b in f.bodies] == [1, 7]
        n = JOINT_COUNTS[sensor]
        assert f.bodies[0].joints.shape == (n, 3) and f.bodies[0].state.shape == (n,)
        assert f.bodies[0].state.dtype == np.int8 and set(f.bodies[1].state) == {1}
        np.testing.assert_array_equal(f.bodies[0].joints, [j[:3] for j in d["bodies"][0]["joints"]])


def test_empty_bodies_and_integer_coordinates_are_valid():
    d = _frame(bodies=())
    assert parse_frame(d).bodies == ()
    d = _frame()
    d["bodies"][0]["joints"][0] = [0, 1, 2, 0]
    d["t"] = 3
    f = parse_frame(d)
    assert f.t_s == 3.0 and f.bodies[0].joints[0].tolist() == [0.0, 1.0, 2.0]
    assert MAX_BODIES == 6
    d = _frame(bodies=tuple((i, 2) for i in range(6)))
    assert len(parse_frame(d).bodies) == 6


def test_joint_arrays_are_read_only():
    f = parse_frame(_frame())
    with pytest.raises(ValueError):
        f.bodies[0].joints[0, 0] = 9.0


# ------------------------------------------------------------------------------ rejects
def test_bad_json_and_not_an_object():
    _reject(b"{not json", "bad_json", "not valid JSON", "line 1")
    _reject("", "bad_json")
    _reject(b"\xff\xfe{}", "bad_json", "UTF-8")
    _reject("[1, 2, 3]", "bad_json", "JSON object", "array")
    _reject("42", "bad_json", "number")
    _reject('"skel/1"', "bad_json", "string")


def test_nan_and_infinity_literals_rejected():
    for lit in ("NaN", "Infinity", "-Infinity"):
        d = json.dumps(_frame()).replace('"t": 1.5', f'"t": {lit}')
        _reject(d, "non_finite", lit)
    d = json.dumps(_frame())
    first = d.index("[[") + 2
    d = d[:first] + "NaN" + d[d.index(",", first):]
    _reject(d, "non_finite", "NaN")
    # a number that overflows to inf in JSON
    d = json.dumps(_frame()).replace('"t": 1.5', '"t": 1e400')
    _reject(d, "t", "finite")
    d = _frame()
    d["bodies"][0]["joints"][3][1] = 1e400
    _reject(json.dumps(d).replace("Infinity", "1e400"), "non_finite", "bodies[0].joints[3][1]")
    # NaN in an already-decoded dict
    d = _frame()
    d["bodies"][0]["joints"][2][0] = float("nan")
    _reject(d, "non_finite", "bodies[0].joints[2][0]")


@pytest.mark.parametrize(
    "key, value, reason, words",
    [
        ("schema", "skel/2", "schema", ("'skel/2'", "'skel/1'")),
        ("schema", 1, "schema", ("skel/1",)),
        ("sensor", "kinect_v3", "sensor", ("kinect_v3", "kinect_v1", "kinect_v2", "azure_kinect")),
        ("sensor", None, "sensor", ("valid",)),
        ("units", "cm", "units", ("'cm'", "'m'", "'mm'")),
        ("frame", "world", "frame", ("'world'", "'camera'", "'robot'")),
        ("t", "now", "t", ("number",)),
        ("t", True, "t", ("boolean",)),
        ("t", None, "t", ("null",)),
        ("bodies", {}, "bodies", ("array",)),
        ("bodies", "x", "bodies", ("array",)),
    ],
)
def test_top_level_field_rejects(key, value, reason, words):
    d = _frame()
    d[key] = value
    _reject(d, reason, *words)
    _reject(json.dumps(d), reason, *words)


def test_missing_unknown_and_duplicate_keys():
    d = _frame()
    del d["units"]
    _reject(d, "missing_field", "'units'", "'schema'")
    d = _frame()
    d["extra"] = 1
    _reject(d, "unknown_field", "'extra'", "'bodies'")
    d = _frame()
    d["bodies"][0]["name"] = "bob"
    _reject(d, "unknown_field", "bodies[0].", "'name'", "'joints'")
    d = _frame()
    del d["bodies"][0]["joints"]
    _reject(d, "missing_field", "'joints'")
    text = json.dumps(_frame()).replace('"units": "m"', '"units": "m", "units": "mm"')
    _reject(text, "duplicate_key", "'units'")


def test_too_many_bodies_and_bad_body_objects():
    _reject(_frame(bodies=tuple((i, 2) for i in range(7))), "bodies", "7 bodies", "6")
    d = _frame()
    d["bodies"].append([1, 2])
    _reject(d, "bodies", "bodies[1]", "object")


@pytest.mark.parametrize("bad_id", [True, False, 1.0, "1", None, -1, 2**64])
def test_body_id_must_be_a_non_negative_int(bad_id):
    d = _frame()
    d["bodies"][0]["id"] = bad_id
    _reject(d, "body_id", "bodies[0].id")


def test_large_kinect_v2_tracking_ids_accepted_and_duplicates_rejected():
    d = _frame("kinect_v2", bodies=((72057594037930001, 2), (72057594037930002, 2)))
    assert [b.id for b in parse_frame(json.dumps(d)).bodies] == [72057594037930001, 72057594037930002]
    _reject(_frame(bodies=((3, 2), (4, 2), (3, 1))), "duplicate_body", "bodies[2].id", "3")


@pytest.mark.parametrize("sensor", SENSORS)
def test_wrong_joint_count(sensor):
    n = JOINT_COUNTS[sensor]
    for k in (n - 1, n + 1, 0):
        d = _frame(sensor)
        joints = d["bodies"][0]["joints"]
        d["bodies"][0]["joints"] = (joints * 2)[:k]
        _reject(d, "joint_count", f"has {k} joints", f"exactly {n}")
    d = _frame(sensor)
    d["bodies"][0]["joints"] = {"a": 1}
    _reject(d, "joint_count", f"{n}")


@pytest.mark.parametrize(
    "joint, words",
    [
        ([0.0, 1.0, 2.0], ("[x, y, z, state]",)),
        ([0.0, 1.0, 2.0, 2, 5], ("[x, y, z, state]",)),
        ("abc", ("[x, y, z, state]",)),
        ([True, 1.0, 2.0, 2], ("joints[4][0]", "number", "boolean")),
        ([0.0, "1", 2.0, 2], ("joints[4][1]", "number", "string")),
        ([0.0, 1.0, None, 2], ("joints[4][2]", "null")),
        ([0.0, 1.0, 2.0, 3], ("joints[4][3]", "0 (not tracked)", "1 (inferred)", "2 (tracked)")),
        ([0.0, 1.0, 2.0, -1], ("state",)),
        ([0.0, 1.0, 2.0, 2.0], ("state",)),
        ([0.0, 1.0, 2.0, True], ("state",)),
        ([0.0, 1.0, 2.0, "2"], ("state",)),
    ],
)
def test_bad_joint_values(joint, words):
    d = _frame()
    d["bodies"][0]["joints"][4] = joint
    _reject(d, "joint_value", "bodies[0].joints[4]", *words)


def test_out_of_range_coordinates_depend_on_units():
    d = _frame(units="m")
    d["bodies"][0]["joints"][5][2] = 10.0
    parse_frame(d)  # the bound itself is fine
    d["bodies"][0]["joints"][5][2] = -10.001
    _reject(d, "out_of_range", "bodies[0].joints[5][2]", "10 m")
    d = _frame(units="mm")
    d["bodies"][0]["joints"][5][0] = 9999.0
    parse_frame(d)
    d["bodies"][0]["joints"][5][0] = 10001.0
    _reject(d, "out_of_range", "10000")
    d["bodies"][0]["joints"][5][0] = 10**400  # an int no double holds
    _reject(d, "out_of_range")


def test_oversized_input():
    d = _frame("azure_kinect", bodies=tuple((i, 2) for i in range(6)))
    small = json.dumps(d).encode()
    assert len(small) < MAX_DATAGRAM_BYTES
    parse_frame(small, max_bytes=MAX_DATAGRAM_BYTES)
    padded = small[:-1] + b" " * (MAX_DATAGRAM_BYTES - len(small) + 1) + b"}"
    assert len(padded) == MAX_DATAGRAM_BYTES + 1
    with pytest.raises(FrameError) as ei:
        parse_frame(padded, max_bytes=MAX_DATAGRAM_BYTES)
    assert ei.value.reason == "oversized" and str(MAX_DATAGRAM_BYTES) in str(ei.value)
    parse_frame(padded)  # within the (larger) line/body limit
    big = b" " * MAX_FRAME_BYTES + small
    _reject(big, "oversized", str(MAX_FRAME_BYTES))
    _reject(big.decode(), "oversized")
    # a str whose UTF-8 encoding (not its length) exceeds the limit
    _reject('{"schema": "' + "\u20ac" * (MAX_FRAME_BYTES // 3 + 10) + '"}', "oversized")


def test_reasons_are_a_closed_set():
    assert len(set(REASONS)) == len(REASONS)
    with pytest.raises(ValueError, match="not one of"):
        FrameError("no_such_reason", "x")


# ---------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("sensor", SENSORS)
def test_round_trip(sensor):
    d = _frame(sensor, "mm", bodies=((0, 2), (5, 1), (2**63, 0)), frame="robot", t=-12.25)
    f = parse_frame(d)
    b = frame_to_bytes(f)
    assert b" " not in b and b"\n" not in b
    g = parse_frame(b)
    assert (g.t_s, g.sensor, g.units, g.frame) == (f.t_s, f.sensor, f.units, f.frame)
    for x, y in zip(f.bodies, g.bodies):
        assert x.id == y.id
        np.testing.assert_array_equal(x.joints, y.joints)  # exact: shortest repr floats
        np.testing.assert_array_equal(x.state, y.state)
    assert json.loads(b) == d
    assert frame_to_bytes(g) == b


def test_frame_to_bytes_refuses_an_invalid_frame():
    f = parse_frame(_frame())
    bad = SkeletonFrame(f.t_s, f.sensor, f.units, f.frame, (f.bodies[0], f.bodies[0]))
    with pytest.raises(FrameError) as ei:
        frame_to_bytes(bad)
    assert ei.value.reason == "duplicate_body"


# ------------------------------------------------------------------------- reject counter
def test_reject_counter_counts_per_reason_and_keeps_the_last_error():
    times = iter([100.0, 200.0, 300.0])
    c = RejectCounter(clock=lambda: next(times))
    assert c.parse(json.dumps(_frame())) is not None
    assert c.parse(b"[]") is None
    assert c.parse(json.dumps(_frame(sensor="kinect_v2")).replace("kinect_v2", "kinect_v9")) is None
    c.reject("socket", "recv failed")
    s = c.snapshot()
    assert (s.accepted, s.rejected, c.total, c.accepted) == (1, 3, 3, 1)
    assert s.by_reason == {"bad_json": 1, "sensor": 1, "socket": 1}
    assert c.count("sensor") == 1 and c.count("t") == 0
    assert (s.last_reason, s.last_message, s.last_time_s) == ("socket", "recv failed", 300.0)
    c2 = RejectCounter(clock=lambda: 5.0)
    c2.parse("{")
    assert "bad_json" in c2.snapshot().last_message and c2.snapshot().to_json()["rejected"] == 1
    c.reset()
    assert c.snapshot().to_json() == {
        "accepted": 0, "rejected": 0, "by_reason": {}, "last_reason": None, "last_message": None, "last_time_s": None,
    }


def test_reject_counter_is_thread_safe():
    c = RejectCounter()
    err = FrameError("t", "bad t")

    def work():
        for _ in range(2000):
            c.reject(err)
            c.accept()

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert c.total == 8000 and c.accepted == 8000 and c.count("t") == 8000


# ---------------------------------------------------------------------------- joint maps
def test_kinect_v1_names_unchanged_for_the_simulator():
    m = SENSOR_MAPS["kinect_v1"]
    assert m.joints == KINECT_V1_JOINTS and m.joint_count == 20 and m.bone_count == 19 == len(KINECT_V1_BONES)
    assert m.bone_names() == tuple((a, b) for a, b, _ in KINECT_V1_BONES)
    assert all(cls in DEFAULT_RADII_M for _, _, cls in KINECT_V1_BONES)


@pytest.mark.parametrize("sensor, joints, bones, first, last", [
    ("kinect_v1", 20, 19, "HipCenter", "FootRight"),
    ("kinect_v2", 25, 24, "SpineBase", "ThumbRight"),
    ("azure_kinect", 32, 26, "PELVIS", "EAR_RIGHT"),
])
def test_sensor_maps_are_trees_in_sdk_order(sensor, joints, bones, first, last):
    m = SENSOR_MAPS[sensor]
    assert m.sensor == sensor and m.joint_count == joints == JOINT_COUNTS[sensor] and m.bone_count == bones
    assert m.joints[0] == first and m.joints[-1] == last
    assert len(m.limbs) == bones and all(c in DEFAULT_RADII_M for c in m.limbs)
    # each child has exactly one parent and the bones connect every non-skipped joint to the root
    children = [b for _, b in m.bones]
    assert len(set(children)) == len(children) and 0 not in children
    reach = {0}
    for _ in range(joints):
        reach |= {b for a, b in m.bones if a in reach}
    assert reach == {i for i, n in enumerate(m.joints) if n not in m.skipped}


def test_specific_sdk_indices():
    v2, az = SENSOR_MAPS["kinect_v2"], SENSOR_MAPS["azure_kinect"]
    assert v2.index("SpineShoulder") == 20 and v2.index("HandTipLeft") == 21 and v2.index("ThumbRight") == 24
    assert (v2.index("SpineMid"), v2.index("SpineShoulder")) in v2.bones
    assert (v2.index("WristLeft"), v2.index("ThumbLeft")) in v2.bones
    assert az.index("HEAD") == 26 and az.index("NOSE") == 27 and az.index("CLAVICLE_RIGHT") == 11
    assert (az.index("SPINE_CHEST"), az.index("CLAVICLE_LEFT")) in az.bones
    assert set(az.skipped) == {"NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT"}
    assert not any(az.joints[b] in az.skipped for _, b in az.bones)


def test_frames_are_not_mutated_by_parsing():
    d = _frame()
    snapshot = copy.deepcopy(d)
    parse_frame(d)
    assert d == snapshot


# ------------------------------------------------------------------------------ body size
def test_body_size_is_a_reason_and_judged_from_tracked_long_bones_only():
    from app.skeleton.body_size import MAX_BODY_HEIGHT_M, MIN_BODY_HEIGHT_M, body_height_m

    assert {"body_size", "duplicate_t", "out_of_order"} <= set(REASONS)
    assert (MIN_BODY_HEIGHT_M, MAX_BODY_HEIGHT_M) == (0.5, 2.5)
    for sensor in SENSORS:
        J = standing_pose(sensor)
        n = len(J)
        h = body_height_m(J, np.full(n, 2), sensor)
        assert 1.6 < h < 1.8
        assert body_height_m(J * 1000.0, np.full(n, 2), sensor, "mm") == pytest.approx(h)
        assert body_height_m(J, np.full(n, 1), sensor) is None  # inferred joints are not used
        assert body_height_m(J, np.zeros(n), sensor) is None
    d = _frame(units="mm")
    for j in d["bodies"][0]["joints"]:
        j[:3] = [v / 1000.0 for v in j[:3]]  # metres in a frame declared mm
    err = _reject(d, "body_size", "bodies[0]", "0.5-2.5 m", "'mm'")
    assert err.field == "bodies[0]"
    assert parse_frame(d, check_size=False).units == "mm"  # e.g. replaying an old recording
