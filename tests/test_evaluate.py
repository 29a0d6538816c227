"""The safety evaluation: the motion library (valid skel/1, open loop, exportable), the
avoidability rule on constructed cases, and ``riskspace evaluate`` (deterministic summary,
outputs, ``--motions DIR``). Kept cheap: short cuts of the motions, one controller."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.evaluate import evaluate, parse_controllers, write_outputs
from app.errors import ParamError
from app.runtime import params as P
from app.sim.avoidability import analyse
from app.sim.motions import (
    MOTIONS,
    Motion,
    builtin_motion,
    builtin_motions,
    export_motions,
    load_motion,
)
from app.sim.scenarios import person_pose
from app.skeleton.format import parse_frame
from app.skeleton.frame import INFERRED, NOT_TRACKED, TRACKED, Body, SkeletonFrame


@pytest.fixture(scope="module")
def library():
    return builtin_motions()


def _frames(poses, rate=30.0):
    out = []
    for k, J in enumerate(poses):
        J = np.round(np.asarray(J, float), 4)
        out.append(SkeletonFrame(round(k / rate, 6), "kinect_v1", "m", "robot",
                                 (Body(1, J, np.full(20, TRACKED, dtype=np.int8)),)))
    return out


def test_library_covers_the_brief(library):
    assert len(library) >= 12
    names = {m.name for m in library}
    assert names == set(MOTIONS)
    for m in library:
        assert m.description and 8.0 <= m.duration_s <= 12.0, m.name


def test_every_frame_parses_and_time_increases(library):
    for m in library:
        text = m.to_ndjson().splitlines()
        assert text[0].startswith("#")
        ts = []
        for line in text[1:]:
            f = parse_frame(line)
            assert (f.sensor, f.units, f.frame) == ("kinect_v1", "m", "robot")
            ts.append(f.t_s)
        assert ts[0] == 0.0 and np.all(np.diff(ts) > 0), m.name
        # the file round-trips to the very same frames (so --motions DIR reproduces a built-in run)
        g = [parse_frame(line) for line in text[1:]]
        for a, b in zip(m.frames, g):
            assert a.t_s == b.t_s and len(a.bodies) == len(b.bodies)
            for ba, bb in zip(a.bodies, b.bodies):
                assert np.array_equal(ba.joints, bb.joints) and np.array_equal(ba.state, bb.state)


def test_people_move_like_people(library):
    """No teleporting joints: every joint of every tracked body moves < 6 m/s between frames
    (a jog's swinging foot ~5 m/s), bodies keep their ids, nobody is under the floor."""
    for m in library:
        fr = m.reference_frames
        for a, b in zip(fr[:-1], fr[1:]):
            prev = {x.id: x.joints for x in a.bodies}
            for x in b.bodies:
                assert np.min(x.joints[:, 2]) > 0.0, m.name
                if x.id in prev:
                    v = np.linalg.norm(x.joints - prev[x.id], axis=1).max() / (b.t_s - a.t_s)
                    assert v < 6.0, (m.name, b.t_s, v)


def test_generators_are_deterministic():
    a, b = builtin_motion("noisy_sensor"), builtin_motion("noisy_sensor")
    assert a.to_ndjson() == b.to_ndjson()


def test_noisy_sensor_has_the_promised_defects():
    m = builtin_motion("noisy_sensor")
    t = np.array([f.t_s for f in m.frames])
    assert np.max(np.diff(t)) >= 0.8  # the blackout
    assert len(m.frames) < len(m.truth)  # dropped frames
    states = np.concatenate([b.state for f in m.frames for b in f.bodies])
    assert np.any(states == INFERRED) and np.any(states == NOT_TRACKED)


def test_walking_into_the_pedestal_is_unavoidable():
    poses = [person_pose(np.array([1.2 - 0.03 * k, 0.0, 0.0]), math.pi) for k in range(40)]  # stops at 0.03 m
    av = analyse(_frames(poses), task="hold")
    assert not av.avoidable and av.criterion == "fixed_geometry"
    assert av.robot_capsule in ("base_link#0", "link1#0") and av.bone.startswith("body1:")
    assert av.t_s is not None and av.reason


def test_standing_far_away_is_avoidable():
    poses = [person_pose(np.array([1.5, 0.0, 0.0]), math.pi) for _ in range(30)]
    av = analyse(_frames(poses), task="hold")
    assert av.avoidable and av.criterion == "" and av.onset_s is None
    assert av.best_clearance_m > 0.25


def test_a_hand_appearing_on_the_tool_is_unavoidable():
    """No time to react: the person is first seen already within 0.5 d̄_C of the arm."""
    tool = np.array([0.548, 0.0, 0.979])
    pose = person_pose(np.array([1.0, -0.25, 0.0]), math.pi, reach={"Right": (tool + [0.0, -0.1, 0.0], 1.0)})
    av = analyse(_frames([pose] * 10), task="hold")
    assert not av.avoidable and av.criterion == "reachability" and av.onset_s == 0.0


def test_a_slow_hand_stopping_at_the_tool_is_avoidable_by_retreating():
    """The DP path: the hand ends 3 cm from the tool at its nominal pose, slowly (~0.3 m/s), far
    from the pedestal and the shoulder: the arm can move away."""
    from app.sim.scenarios import min_jerk

    tool = np.array([0.548, 0.0, 0.979])
    poses = [person_pose(np.array([1.0, -0.25, 0.0]), math.pi,
                         reach={"Right": (tool + [0.0, -0.12, 0.0], min_jerk(k / 60.0))}) for k in range(90)]
    av = analyse(_frames(poses), task="hold")
    assert av.avoidable and av.onset_s is not None and av.onset_s > 0.0
    assert av.best_clearance_m >= av.margin_m


def test_controllers_come_from_the_params_table():
    assert parse_controllers(None) == list(P.CONTROLLERS)
    with pytest.raises(ParamError, match="choose from"):
        parse_controllers("vic,nope")


def _tiny():
    return [builtin_motion("jab_1ms").cut(1.5), builtin_motion("appear_inside").cut(1.5)]


def test_tiny_evaluation_is_byte_identical(tmp_path):
    texts = []
    for k in range(2):
        res = evaluate(_tiny(), ["vic"], "hold", {}, progress=False)
        p = write_outputs(res, tmp_path / f"run{k}")
        texts.append(p["json"].read_bytes())
    assert texts[0] == texts[1]
    s = json.loads(texts[0])
    assert [(r["motion"], r["controller"]) for r in s["rows"]] == [("jab_1ms", "vic"), ("appear_inside", "vic")]
    for r in s["rows"]:
        for k in ("avoidable", "avoidability_reason", "collisions", "min_distance_m", "ticks"):
            assert k in r
        assert r["ticks"] == 1501


def test_parallel_jobs_give_the_serial_summary(tmp_path):
    motions = [builtin_motion("jab_1ms").cut(0.6), builtin_motion("stand_far").cut(0.6)]
    a = evaluate(motions, ["vic"], "hold", {}, jobs=1, progress=False)["summary"]
    b = evaluate(motions, ["vic"], "hold", {}, jobs=2, progress=False)["summary"]
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_cli_writes_outputs_and_reads_exported_motions(tmp_path, capsys):
    from app.cli import main

    m = builtin_motion("jab_1ms").cut(1.2)
    mdir = tmp_path / "motions"
    export_motions(mdir, [m])
    assert load_motion(mdir / "jab_1ms.ndjson").description == m.description
    out_file, out_builtin = tmp_path / "from_file", tmp_path / "builtin"
    assert main(["evaluate", "--motions", str(mdir), "--controllers", "vic", "--task", "hold", "--quiet",
                 "--out", str(out_file)]) == 0
    for name in ("summary.json", "summary.md", "clearance.png"):
        assert (out_file / name).stat().st_size > 0
    assert "jab_1ms" in (out_file / "summary.md").read_text()
    # the exported file gives the same rows as the built-in motion
    assert main(["evaluate", "--only", "jab_1ms", "--duration", "1.2", "--controllers", "vic", "--task", "hold",
                 "--quiet", "--out", str(out_builtin)]) == 0
    a = json.loads((out_file / "summary.json").read_text())
    b = json.loads((out_builtin / "summary.json").read_text())
    assert a["rows"] == b["rows"]
    capsys.readouterr()


def test_cli_export_motions_alone(tmp_path, capsys):
    from app.cli import main

    assert main(["evaluate", "--export-motions", str(tmp_path / "m"), "--only", "stand_far,jab_2ms"]) == 0
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["jab_2ms.ndjson", "stand_far.ndjson"]
    assert "wrote 2 motions" in capsys.readouterr().out


def test_bad_motion_folder_is_a_param_error(tmp_path):
    from app.evaluate import select_motions

    with pytest.raises(ParamError, match="not a directory"):
        select_motions(tmp_path / "missing")
    with pytest.raises(ParamError, match="unknown motion"):
        select_motions(None, "nope")


def test_motion_cut_keeps_the_start():
    m = builtin_motion("stand_far")
    c = m.cut(1.0)
    assert isinstance(c, Motion) and c.duration_s == pytest.approx(1.0) and c.frames[0] is m.frames[0]
