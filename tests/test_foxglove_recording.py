"""The Foxglove channels of a recording (app.runtime.foxglove_scene via app.runtime.recording):
every message decodes with the schema stored in the file (protobuf: the file's descriptor set,
as Foxglove decodes it; /risk: JSON schema), and what they draw is the arm's kinematics and the
run's risk — checked against pinocchio and the recorded trajectory, not against themselves."""

from __future__ import annotations

import dataclasses

import collections
import json

import numpy as np
import pytest

from app.runtime.engine import Engine, EngineConfig
from app.runtime.foxglove_scene import (
    CLEAR_RGBA,
    RISK_SCHEMA,
    SCENE_HZ,
    TOPICS,
    FoxgloveScene,
    risk_rgba,
    z_to,
)
from app.runtime.recording import CHANNELS, read_recording
from app.runtime.replay import replay

jsonschema = pytest.importorskip("jsonschema")
pytest.importorskip("mcap_protobuf")
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

TICKS = 1500  # 1.5 s at 1 kHz: exp2's person reaches into the buffer (active pairs) well before


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    eng = Engine(EngineConfig(realtime=False, scenario="exp2", source="sim:exp2"))
    eng.start_recording(path)
    eng.run_ticks(TICKS)
    status = eng.stop_recording()
    assert status["error"] is None and "foxglove_error" not in status
    return path, eng.robot


class JsonDecoders(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def pb_decode(msg):
    """A foxglove-sdk message through its own schema (encode, then decode as a reader would)."""
    sch = type(msg).get_schema()
    record = Schema(id=1, name=sch.name, encoding=sch.encoding, data=sch.data)
    return DecoderFactory().decoder_for("protobuf", record)(msg.encode())


def decoded(path):
    """Every message of the Foxglove channels: (topic, schema name, encoding, log time, decoded, schema data)."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoders()])
        for schema, channel, message, obj in reader.iter_decoded_messages(topics=list(TOPICS)):
            out.append((channel.topic, schema.name, schema.encoding, message.log_time, obj, schema.data))
    return out


def test_every_foxglove_message_decodes_with_its_schema(run):
    path, _ = run
    msgs = decoded(path)
    counts = collections.Counter(t for t, *_ in msgs)
    assert set(counts) == set(TOPICS)
    expected = TICKS / 1000.0 * SCENE_HZ
    for topic in TOPICS:  # ~30 Hz: one per published snapshot, none twice for one tick
        assert 0.8 * expected <= counts[topic] <= expected + 2, (topic, counts[topic])
    names = {t: (n, e) for t, n, e, *_ in msgs}
    assert names["/tf"] == ("foxglove.FrameTransforms", "protobuf")
    assert names["/scene"] == ("foxglove.SceneUpdate", "protobuf")
    assert names["/joint_states"] == ("foxglove.JointStates", "protobuf")
    assert names["/risk"] == ("riskspace.Risk", "jsonschema")
    risk_schema = json.loads(next(d for t, *_, d in msgs if t == "/risk"))
    assert risk_schema == RISK_SCHEMA
    jsonschema.Draft202012Validator.check_schema(risk_schema)
    validator = jsonschema.Draft202012Validator(risk_schema)
    for topic, _, _, log_time, obj, _ in msgs:
        if topic == "/risk":
            validator.validate(obj)  # raises on any field missing, extra or of the wrong type
            assert log_time == round(obj["t_s"] * 1e9)
        else:
            assert obj.ByteSize() > 0
    scene_times = sorted(lt for t, _, _, lt, *_ in msgs if t == "/scene")
    assert min(np.diff(scene_times)) >= 0.5e9 / SCENE_HZ  # never faster than 60 Hz


def test_tf_and_robot_capsules_are_the_arms_kinematics(run):
    """/tf's link poses and /scene's robot cylinders equal pinocchio's FK at /joint_states's q."""
    path, robot = run
    msgs = decoded(path)
    by_time = collections.defaultdict(dict)
    for topic, _, _, lt, obj, _ in msgs:
        by_time[lt][topic] = obj
    checked = 0
    for lt, m in sorted(by_time.items())[::7]:
        q = np.array([j.position for j in m["/joint_states"].joints])
        assert [j.name for j in m["/joint_states"].joints] == list(robot.joint_names)
        kin = robot.kinematics(q, np.zeros(robot.n))
        tf = {t.child_frame_id: t for t in m["/tf"].transforms}
        assert {t.parent_frame_id for t in m["/tf"].transforms} == {"world"}
        for i, link in enumerate(["base_link", "link1", "link2", "link3", "link4", "link5", "link6"]):
            t = tf[link]
            p = [t.translation.x, t.translation.y, t.translation.z]
            np.testing.assert_allclose(p, kin.p_world_link[i], atol=1e-12)
            R = _rot(t.rotation)
            np.testing.assert_allclose(R, kin.R_world_link[i], atol=1e-12)
        assert "tool" in tf
        a, b = robot.capsules_world(kin)
        ent = {e.id: e for e in m["/scene"].entities}
        assert set(ent) == {"robot", "human", "risk_lines", "target"}
        assert all(e.frame_id == "world" for e in ent.values())
        cyl = ent["robot"].cylinders
        long = [k for k in range(len(a)) if np.linalg.norm(b[k] - a[k]) > 1e-9]
        assert len(cyl) == len(long)
        for c, k in zip(cyl, long):
            L = np.linalg.norm(b[k] - a[k])
            np.testing.assert_allclose(_xyz(c.pose.position), 0.5 * (a[k] + b[k]), atol=1e-12)
            np.testing.assert_allclose(_rot(c.pose.orientation)[:, 2], (b[k] - a[k]) / L, atol=1e-12)  # cylinder axis z
            np.testing.assert_allclose([c.size.x, c.size.z], [2 * robot.capsules.radius_m[k], L], atol=1e-12)
            assert c.bottom_scale == c.top_scale == 1.0  # a cylinder, not a cone
        centres = [_xyz(s.pose.position) for s in ent["robot"].spheres]  # every end point has its sphere
        for p in np.vstack([a, b]):
            assert min(np.linalg.norm(c - p) for c in centres) < 1e-12
        checked += 1
    assert checked >= 5


def test_people_risk_lines_and_target_are_the_snapshots(run):
    """Risk lines join the witness points of the active pairs, coloured by their r (5); a person's
    capsule takes the colour of its largest r, blue outside every buffer; the target is drawn."""
    _, robot = run
    eng = Engine(EngineConfig(realtime=False, scenario="exp2", source="sim:exp2"))
    scene = FoxgloveScene(robot)
    seen_pairs = 0
    for _ in range(12):
        eng.run_ticks(150)
        snap = eng.snapshot()
        m = {t: (o if t == "/risk" else pb_decode(o)) for t, o in scene.messages(snap, 0)}
        ent = {e.id: e for e in m["/scene"].entities}
        pairs = [p for p in snap.get("active", []) if p["x_robot"] is not None]
        lines = ent["risk_lines"].lines
        assert len(lines) == (1 if pairs else 0)
        if pairs:
            seen_pairs += len(pairs)
            pts = np.array([_xyz(p) for p in lines[0].points])
            np.testing.assert_array_equal(pts, np.array([x for p in pairs for x in (p["x_robot"], p["x_other"])]))
            for c, p in zip(lines[0].colors[::2], pairs):
                assert (c.r, c.g, c.b) == pytest.approx(risk_rgba(p["r"])[:3])
        worst = collections.defaultdict(float)
        for p in pairs:
            worst[p["other"]] = max(worst[p["other"]], p["r"])
        human = snap["human"]
        long = [k for k in range(len(human["labels"])) if np.linalg.norm(np.subtract(human["b"][k], human["a"][k])) > 1e-9]
        assert len(ent["human"].cylinders) == len(long)
        for c, k in zip(ent["human"].cylinders, long):
            label = human["labels"][k]
            want = risk_rgba(worst[label]) if label in worst else CLEAR_RGBA
            assert (c.color.r, c.color.g, c.color.b, c.color.a) == pytest.approx(want)
        np.testing.assert_allclose(_xyz(ent["target"].spheres[0].pose.position), snap["target_m"])
        assert m["/risk"]["r_plus_norm"] == snap.get("r_plus_norm") and m["/risk"]["region"] == snap["region"]
    assert seen_pairs > 0, "exp2's person never came inside the buffer"


def test_replay_ignores_the_foxglove_channels_and_stays_bit_exact(run):
    path, _ = run
    data = read_recording(path)
    assert {t for t, _ in data.events} <= set(CHANNELS) and not data.truncated
    res = replay(path)
    assert res.identical and res.states_compared > 100


def test_z_to_turns_z_onto_the_direction():
    rng = np.random.default_rng(1)
    for d in [*rng.normal(size=(50, 3)), [0, 0, 1.0], [0, 0, -1.0], [1e-12, 0, -1.0]]:
        d = np.asarray(d, float) / np.linalg.norm(d)
        q = z_to(d)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(_rot_xyzw(q)[:, 2], d, atol=1e-9)


def test_risk_colour_ramp():
    assert risk_rgba(0.0)[:3] == (0.0, 1.0, 0.0) and risk_rgba(1.0)[:3] == (1.0, 0.0, 0.0)
    assert risk_rgba(7.0) == risk_rgba(1.0) and risk_rgba(-1.0) == risk_rgba(0.0)


def _xyz(p):
    return np.array([p.x, p.y, p.z])


def _rot(q):
    return _rot_xyzw((q.x, q.y, q.z, q.w))


def _rot_xyzw(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_shipped_layout_names_real_channels_and_fields():
    """docs/foxglove-layout.json: every panel of the tree is configured, the 3D panel shows /scene
    in the frame the scene is drawn in, and every plotted path is a field of the /risk schema."""
    from pathlib import Path

    from app.runtime.foxglove_scene import WORLD

    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    ids = []

    def walk(node):
        if isinstance(node, str):
            ids.append(node)
        else:
            walk(node["first"])
            walk(node["second"])

    walk(layout["layout"])
    assert sorted(ids) == sorted(layout["configById"])
    three_d = layout["configById"]["3D!riskspace"]
    assert three_d["followTf"] == WORLD and three_d["topics"]["/scene"]["visible"]
    paths = [p["value"] for k, c in layout["configById"].items() if k.startswith("Plot!") for p in c["paths"]]
    assert paths
    for path in paths:
        topic, fld = path.split(".", 1)
        assert topic in TOPICS and topic == "/risk" and fld in RISK_SCHEMA["properties"], path
        assert RISK_SCHEMA["properties"][fld]["type"] in ("number", "integer", ["number", "null"])


def test_scenes_are_drawn_on_the_recorders_thread_not_the_loops(tmp_path, monkeypatch):
    """The loop only queues the snapshot it already built; pinocchio and protobuf run on the writer."""
    import threading

    from app.runtime import foxglove_scene

    threads = set()
    real = foxglove_scene.FoxgloveScene.messages

    def spy(self, snap, stamp_ns):
        threads.add(threading.current_thread().name)
        return real(self, snap, stamp_ns)

    monkeypatch.setattr(foxglove_scene.FoxgloveScene, "messages", spy)
    eng = Engine(EngineConfig(realtime=False, scenario="exp2", source="sim:exp2"))
    eng.start_recording(tmp_path / "t.mcap")
    eng.run_ticks(200)
    eng.stop_recording()
    assert threads == {"recorder"}


def test_close_waits_for_a_backlog_of_scenes_while_the_writer_progresses(tmp_path):
    """A fast headless run leaves many snapshots queued: close() keeps waiting while the writer
    makes progress (its timeout is for a writer that makes none), so the file ends complete."""
    from app.runtime.recording import Recorder

    eng = Engine(EngineConfig(realtime=False, scenario="exp2", source="sim:exp2"))
    eng.run_ticks(1200)
    snap = eng.snapshot()
    rec = Recorder(tmp_path / "b.mcap", robot=eng.robot)
    rec.put("/meta", 0, 0.0, eng._meta())
    n = 400
    for k in range(n):
        rec.put_snapshot(dataclasses.replace(snap, tick=k * 40, t_s=k * 0.04))
    rec.put("/report", n * 40, n * 0.04, {"report": eng.report()})
    rec.close(timeout_s=0.05)  # far less than 400 scenes take
    assert rec.status()["active"] is False and rec.error is None
    data = read_recording(tmp_path / "b.mcap")
    assert not data.truncated and data.report is not None
    assert sum(1 for t, *_ in decoded(tmp_path / "b.mcap") if t == "/scene") == n


def test_the_recorders_thread_gives_the_loops_real_time_priority_back(tmp_path):
    """The recorder is started from the loop's thread, whose SCHED_FIFO its thread inherits; it
    must drop it (it now draws scenes) so that the loop preempts it whenever a tick is due."""
    import os
    import threading
    import time

    from app.runtime.recording import Recorder

    out = {}

    def as_the_loop():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (AttributeError, OSError, PermissionError):
            out["skip"] = True
            return
        rec = Recorder(tmp_path / "rt.mcap")
        time.sleep(0.2)
        out["policy"] = os.sched_getscheduler(rec._thread.native_id)
        rec.close()

    t = threading.Thread(target=as_the_loop)
    t.start()
    t.join(10)
    if out.get("skip"):
        pytest.skip("SCHED_FIFO not permitted here")
    assert out["policy"] == os.SCHED_OTHER
