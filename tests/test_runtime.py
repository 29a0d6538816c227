"""Engine, recorder, replay and report (headless, no sockets)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from app.errors import ParamError
from app.runtime import params as P
from app.runtime.engine import Engine, EngineConfig
from app.runtime.recording import Recorder, read_recording
from app.runtime.replay import replay
from app.sim.report import REPORT_FIELDS
from app.sim.human import human_joints
from app.skeleton.format import parse_frame


def _engine(scenario="exp2", rate=500.0, **params):
    return Engine(EngineConfig(rate_hz=rate, realtime=False, scenario=scenario, source=f"sim:{scenario}" if scenario else "api"), params)


def _frame(t, joints, frame="robot"):
    return parse_frame({"schema": "skel/1", "t": t, "sensor": "kinect_v1", "units": "m", "frame": frame,
                        "bodies": [{"id": 1, "joints": [[*p, 2] for p in joints.tolist()]}]})


def test_report_has_the_contract_fields():
    eng = _engine()
    eng.run_ticks(500)
    rep = eng.report()
    for f in REPORT_FIELDS:
        assert f in rep, f
    assert rep["ticks"] == 500 and rep["duration_s"] == pytest.approx(1.0)
    assert set(rep["time_in_region_s"]) == {"S_o", "S_Bo", "S_Bp", "S_p"}
    assert sum(rep["time_in_region_s"].values()) == pytest.approx(1.0)
    json.dumps(rep, allow_nan=False)


def test_params_validated_atomically():
    eng = _engine()
    before = dict(eng.params)
    with pytest.raises(ParamError) as e:
        eng.set_params({"sigma_thre": 0.05, "k_r": -1})
    assert e.value.field == "k_r"
    assert eng.params == before  # all or nothing
    with pytest.raises(ParamError, match="known"):
        eng.set_params({"nope": 1})
    eng.set_params({"sigma_thre": 0.05, "controller": "tj"})
    assert eng.params["sigma_thre"] == 0.05 and eng._tick.controller.name == "tj"
    assert P.parse_assignments(["k_r=200", "phi=cubic", "obstacle_velocity=false"]) == {"k_r": 200.0, "phi": "cubic", "obstacle_velocity": False}


def test_run_actions_and_scenarios():
    eng = _engine()
    eng.run_action("pause")
    k = eng.k
    eng.run_ticks(10)
    assert eng.k == k  # paused: the robot's clock stops
    eng.run_action("step", 25)
    assert eng.k == k + 25
    eng.run_action("reset")
    assert eng.k == 0 and not eng.running
    with pytest.raises(ParamError, match="steps"):
        eng.run_action("step", 0)
    with pytest.raises(ParamError, match="action"):
        eng.run_action("jump")
    with pytest.raises(ParamError, match="walkby"):
        eng.load_scenario("nope")
    eng.load_scenario("walkby")
    assert eng.scenario_name == "walkby"


def test_live_source_goes_stale_and_the_arm_brakes_then_resumes():
    eng = _engine(scenario=None, rate=500.0)
    eng.running = True
    eng.qd = np.full(6, 0.8)
    eng.run_ticks(50)  # no frame ever: stale from the start
    snap = eng.snapshot()
    assert snap["stale_braking"] and snap["skeleton"]["stale"]
    speeds = []
    for _ in range(200):
        eng.run_ticks(1)
        speeds.append(np.abs(eng.qd).max())
    assert speeds[-1] < 1e-9  # at rest
    assert np.all(np.diff(speeds) <= 1e-12)  # monotone braking, bounded by the arm's limits
    far = human_joints([2.5, 0, 0])
    for i in range(30):  # fresh frames: it resumes by itself
        eng.push_frame(_frame(i / 30, far), "test")
        eng.run_ticks(16)
    assert not eng.snapshot()["stale_braking"]


def test_record_replay_is_bit_for_bit(tmp_path):
    eng = _engine("exp2")
    path = tmp_path / "run.mcap"
    eng.start_recording(path)
    eng.run_ticks(400)
    eng.set_params({"sigma_thre": 0.05})
    eng.run_ticks(400)
    eng.stop_recording()
    live = eng.report()
    rec = read_recording(path)
    assert not rec.truncated and rec.meta["scenario"] == "exp2"
    assert len(rec.of("/skeleton")) > 20 and len(rec.of("/params")) == 1
    res = replay(path)
    assert res.identical and res.states_compared > 100
    assert res.max_state_diff_rad == 0.0
    np.testing.assert_array_equal(res.engine.q, eng.q)
    for f in ("ticks", "min_distance_m", "max_risk_norm", "region_switches", "time_in_region_s"):
        assert res.report[f] == live[f], f
    # what if: a different parameter changes the outcome and is reported
    what_if = replay(path, {"k_r": 150.0})
    assert what_if.max_state_diff_rad > 0 and not what_if.identical


@pytest.mark.realtime
def test_recording_survives_kill_9(tmp_path):
    """A recorder process killed hard: the file reads up to at most the last 0.2 s."""
    path = tmp_path / "killed.mcap"
    code = f"""
import time, numpy as np
from app.runtime.engine import Engine, EngineConfig
eng = Engine(EngineConfig(rate_hz=500, realtime=True, scenario='walkby', source='sim:walkby'))
eng.start_recording({str(path)!r})
eng.start()
print('ready', flush=True)
time.sleep(60)
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, cwd=os.getcwd(),
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(1.5)
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
    rec = read_recording(path)
    assert rec.truncated
    states = rec.of("/state")
    assert states, "nothing readable"
    last_t = states[-1]["t_s"]
    # the loop ran ~1.5 s before the kill; at most 0.2 s (plus scheduling slack) is lost
    assert last_t > 1.5 - 0.2 - 0.35, (last_t, t_kill)
    res = replay(path)  # and it replays up to the cut
    assert res.truncated and res.identical


def test_full_disk_at_start_is_a_clear_error():
    from app.errors import RiskspaceError

    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    eng = _engine("walkby")
    with pytest.raises(RiskspaceError, match="No space left"):
        eng.start_recording("/dev/full")  # every write fails with ENOSPC
    eng.run_ticks(10)
    assert eng.k == 10


@pytest.mark.realtime
def test_full_disk_stops_the_recording_not_the_loop(tmp_path):
    import errno

    eng = _engine("walkby")
    path = tmp_path / "full.mcap"
    eng.start_recording(path)
    f = eng._recorder._file
    real_write = f.write
    budget = [20_000]  # the disk fills up after ~20 kB

    class Full:
        def __getattr__(self, name):
            return getattr(f, name)

        def write(self, data):
            budget[0] -= len(data)
            if budget[0] < 0:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_write(data)

    full = Full()
    eng._recorder._writer._Writer__stream = full  # mcap's writer holds the file object we gave it
    eng._recorder._file = full
    eng.run_ticks(2000)
    time.sleep(0.6)
    st = eng.recording_status()
    assert not st["active"] and "No space left" in st["error"]
    k = eng.k
    eng.run_ticks(100)  # the loop goes on
    assert eng.k == k + 100
    assert eng.snapshot()["recording"]["error"]


def test_recorder_refuses_bad_paths(tmp_path):
    from app.errors import RiskspaceError

    eng = _engine()
    with pytest.raises(RiskspaceError, match="cannot record"):
        eng.start_recording(tmp_path / "no" / "such" / "dir" / "x.mcap")
    with pytest.raises(RiskspaceError, match="not recording"):
        eng.stop_recording()


@pytest.mark.realtime
def test_loop_thread_applies_changes_between_ticks():
    eng = Engine(EngineConfig(rate_hz=1000, realtime=True, scenario="walkby", source="sim:walkby"))
    eng.start()
    try:
        time.sleep(0.5)
        snap = eng.snapshot()
        assert snap["tick"] > 200 and snap["loop"]["ticks"] > 200
        assert "jitter_us_p99" in snap["loop"]
        eng.set_params({"sigma_thre": 0.02})
        assert eng.params["sigma_thre"] == 0.02
        time.sleep(0.1)
        assert eng.snapshot()["params"]["sigma_thre"] == 0.02
    finally:
        eng.stop()


def test_cli_record_and_replay(tmp_path, capsys):
    from app.cli import main

    run = tmp_path / "r.mcap"
    rep = tmp_path / "rep.json"
    assert main(["record", "--source", "sim:reach", "--task", "triangle", "--duration", "1.0", "--out", str(run),
                 "--report", str(rep), "--quiet", "--rate", "500"]) == 0
    r = json.loads(rep.read_text())
    assert r["ticks"] == 500
    capsys.readouterr()
    assert main(["replay", str(run), "--quiet", "--report", str(tmp_path / "rep2.json")]) == 0
    assert "identical bit for bit" in capsys.readouterr().out
    r2 = json.loads((tmp_path / "rep2.json").read_text())
    assert r2["max_risk_norm"] == r["max_risk_norm"]
    assert main(["replay", str(run), "--quiet", "--set", "dbar_C_m=0.4"]) == 0
    assert main(["replay", str(run), "--quiet", "--set", "dbar_C_m=7"]) == 2  # out of range: clear error


@pytest.mark.realtime
def test_recorder_flushes_every_0_2_s(tmp_path):
    path = tmp_path / "f.mcap"
    rec = Recorder(path)
    rec.put("/meta", 0, 0.0, {"params": {}, "rate_hz": 1000, "q": [0] * 6, "qd": [0] * 6})
    rec.put("/state", 1, 0.001, {"q": [0.0] * 6})
    time.sleep(0.45)
    data = read_recording(path)  # readable while still open
    assert data.truncated and len(data.of("/state")) == 1
    rec.close()
    assert len(read_recording(path).of("/state")) == 1  # closed cleanly: still one state
