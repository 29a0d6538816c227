"""Issue 8: headless runs are functions of their inputs (ticks are the clock), and the engine's
commands stay inside the limits in every scenario and for every controller."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from app.cli import main
from app.runtime.engine import Engine, EngineConfig
from app.sim.report import REPORT_FIELDS
from app.runtime.schedule import FrameSchedule
from app.sim.scenarios import SCENARIOS
from app.skeleton.format import RejectCounter


def _write_walkby(path, seconds=3.0, rate=30.0, shift=None):
    sc = SCENARIOS["walkby"](seed=0)
    pts = np.zeros((3, 3))
    with open(path, "w") as f:
        f.write("# a person walking by\n")
        for i in range(int(seconds * rate)):
            fr = sc.frame_at(i / rate, pts).to_json()
            fr["t"] = 100.0 + i / rate  # stamps need not start at 0
            f.write(json.dumps(fr) + "\n")
        f.write("not json\n")
    return path


def test_schedule_puts_frames_at_the_ticks_of_their_stamps(tmp_path):
    p = _write_walkby(tmp_path / "w.ndjson", seconds=1.0)
    rc = RejectCounter()
    s = FrameSchedule.from_ndjson(p, 1e-3, start_tick=5, rejects=rc)
    assert len(s) == 30 and s.ticks[0] == 5 and s.ticks[1] == 5 + 33 and s.ticks[3] == 5 + 100
    assert rc.total == 1  # the bad line, counted
    nxt, due = s.due(0, 5 + 33)
    assert nxt == 2 and len(due) == 2
    # out-of-order stamps are refused and counted
    f = list(s.frames)
    rc2 = RejectCounter()
    s2 = FrameSchedule.from_frames([f[0], f[2], f[1], f[2], f[3]], 1e-3, rejects=rc2)
    assert len(s2) == 3 and rc2.total == 2


def _record(tmp_path, name, extra=()):
    src = tmp_path / "w.ndjson"
    if not src.exists():
        _write_walkby(src)
    rep = tmp_path / f"{name}.json"
    rc = main(["record", "--source", f"file:{src}", "--duration", "3", "--out", str(tmp_path / f"{name}.mcap"),
               "--report", str(rep), "--quiet", *extra])
    assert rc == 0
    return rep.read_text()


def test_record_from_a_file_is_identical_on_a_busy_machine(tmp_path):
    """Same command, once with a CPU hog beside it: byte-identical reports (ticks are the clock).
    Before, the file was fed at wall-clock pace into a real-time loop."""
    quiet = _record(tmp_path, "quiet")
    stop = threading.Event()

    def hog():
        x = 0
        while not stop.is_set():
            x += sum(i * i for i in range(2000))

    threads = [threading.Thread(target=hog, daemon=True) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        busy = _record(tmp_path, "busy")
    finally:
        stop.set()
    assert quiet == busy
    rep = json.loads(quiet)
    assert rep["ticks"] == 3000 and rep["min_distance_m"] is not None
    for f in REPORT_FIELDS:
        assert f in rep
    # the recording replays bit for bit
    assert main(["replay", str(tmp_path / "quiet.mcap"), "--quiet"]) == 0


def test_file_source_goes_stale_on_tick_time(tmp_path):
    """The file ends after 1 s: 0.2 s of ticks later the arm brakes (stale), whatever the machine."""
    p = _write_walkby(tmp_path / "w.ndjson", seconds=1.0)
    eng = Engine(EngineConfig(realtime=False, scenario=None, source=f"file:{p}"), {"task": "hold"})
    eng.set_schedule(FrameSchedule.from_ndjson(p, eng.dt_s, eng.k, eng.rejects))
    eng.run_ticks(1100)
    assert eng.snapshot()["stale_braking"] is False  # last frame at tick 967, stale from 1167
    eng.run_ticks(300)
    assert eng.snapshot()["stale_braking"] is True


@pytest.mark.parametrize("controller", ["vic", "tj", "vl"])
def test_engine_commands_stay_inside_the_limits(controller):
    """exp2 (a person trying to touch the arm), each controller: the commanded q, qd, qdd never
    leave the limits, and the report says so."""
    eng = Engine(EngineConfig(realtime=False, scenario="exp2"), {"controller": controller})
    lim = eng.limits
    worst_v = worst_q = 0.0
    for _ in range(250):
        eng.run_ticks(10)
        worst_v = max(worst_v, float(np.max(np.abs(eng.qd) / lim.v_max_rad_s)))
        worst_q = max(worst_q, float(np.max(np.maximum(eng.q - lim.q_max_rad, lim.q_min_rad - eng.q))))
    rep = eng.report()
    assert worst_v <= 1 + 1e-9 and worst_q <= 1e-9
    assert rep["max_joint_speed_ratio"] <= 1 + 1e-9
    assert rep["max_joint_accel_ratio"] <= 1 + 1e-9
    assert rep["streamer_clipped_steps"] == 0
    snap = eng.snapshot()
    assert "ssm_margin_m" in snap and 0.0 <= snap["ssm_scale"] <= 1.0
    assert set(snap["saturation"]) == {"task_scale", "avoidance_scale", "bound", "joint"}


def test_ssm_off_keeps_the_task_on_wall_time():
    a = Engine(EngineConfig(realtime=False, scenario="exp2"), {"ssm": False})
    a.run_ticks(500)
    assert a.task_phase_s == pytest.approx(a.k * a.dt_s)
    b = Engine(EngineConfig(realtime=False, scenario="exp2"), {"ssm": True})
    b.run_ticks(500)
    assert b.task_phase_s <= b.k * b.dt_s + 1e-12


def test_tighter_limits_from_config_are_enforced():
    v = [np.nan] * 6
    v[1] = 0.5
    eng = Engine(EngineConfig(realtime=False, scenario="exp2", joint_limits=([np.nan] * 6, [np.nan] * 6, v, [np.nan] * 6)))
    assert eng.limits.v_max_rad_s[1] == 0.5
    eng.run_ticks(2000)
    assert eng.report()["max_joint_speed_ratio"] <= 1 + 1e-9


def test_step_is_bounded():
    from app.errors import ParamError

    eng = Engine(EngineConfig(realtime=False, scenario="exp2", autostart=False))
    with pytest.raises(ParamError):
        eng.run_action("step", 10_001)
    assert eng.run_action("step", 10)["tick"] == 10


@pytest.mark.realtime
def test_accepted_counts_frames_of_a_live_source_with_the_loop_in_its_own_process():
    """Issue 9: `rejected.accepted` stayed 0 while frames arrived (the sources count in the server
    process, the snapshot came from the loop process's counter)."""
    import socket
    import time

    from app.runtime.process import EngineProcess
    from app.skeleton.flood import frame_to_bytes, standing_frame
    from app.inputs import make_source

    eng = EngineProcess(EngineConfig(rate_hz=200, realtime=True, scenario=None, source="udp"))
    src = make_source("udp:127.0.0.1:0", lambda f, r: eng.push_frame(f, "udp"), eng.rejects)
    src.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in range(10):
            tx.sendto(frame_to_bytes(standing_frame(1.0 + k)), ("127.0.0.1", src.port))
            time.sleep(0.02)  # one frame per delivery slot: none superseded
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and eng.snapshot()["skeleton"]["rejected"].get("accepted", 0) < 10:
            time.sleep(0.05)
        assert eng.snapshot()["skeleton"]["rejected"]["accepted"] == 10
    finally:
        tx.close()
        src.stop()
        eng.stop()


@pytest.mark.realtime
def test_the_loop_answers_commands_while_stepping():
    """Issue 9: 'step' with many ticks blocked every command; now the loop works the steps off in
    chunks and answers other commands in between (and the step caller gets its ticks back)."""
    eng = Engine(EngineConfig(rate_hz=1000, realtime=True, scenario="exp2", autostart=False))
    eng.start()
    try:
        out = {}
        t = threading.Thread(target=lambda: out.update(eng.run_action("step", 10_000)))
        k0 = eng.k
        t.start()
        while eng._steps_left == 0 and t.is_alive():
            pass
        eng.set_params({"sigma_thre": 0.02})  # answered between two chunks
        assert eng._steps_left > 0  # ... while the steps are still being worked off
        t.join(60)
        assert out["tick"] == k0 + 10_000 and out["stepping"] == 0
        assert eng.params["sigma_thre"] == 0.02
    finally:
        eng.stop()


def test_both_engines_implement_the_engine_handle():
    from app.runtime.contracts import EngineHandle
    from app.runtime.process import EngineProcess

    eng = Engine(EngineConfig(realtime=False, scenario="exp2"))
    assert isinstance(eng, EngineHandle)
    missing = [n for n in ("loop_alive", "snapshot", "robot_state", "sync_to", "push_frame", "set_params", "run_action",
                           "load_scenario", "start_recording", "stop_recording", "recording_status", "report", "stop")
               if not hasattr(EngineProcess, n)]
    assert not missing


def test_a_recording_made_before_a_parameter_existed_replays_with_the_behaviour_it_had(tmp_path):
    """Parameters added after a recording was made (the serve task's lead-in, position-first
    weight and posture, SSM) must take the value that reproduces the recorded behaviour, not
    today's default: an old exp2 recording replayed with today's task defaults "DIFFERS by up to
    2.84 rad". Simulated here by recording with those values and deleting them from the meta."""
    from app.runtime import params as P
    from app.runtime.recording import read_recording
    from app.runtime.replay import LEGACY_PARAMS, replay

    assert set(LEGACY_PARAMS) <= set(P.SPECS)
    assert any(LEGACY_PARAMS[k] != P.SPECS[k].default for k in LEGACY_PARAMS)  # else the test tests nothing
    run = tmp_path / "old.mcap"
    eng = Engine(EngineConfig(realtime=False, scenario="exp2", source="sim:exp2"), params=dict(LEGACY_PARAMS))
    eng.start_recording(run)
    eng.run_ticks(1500)
    eng.stop_recording()
    rec = read_recording(run)
    for k in LEGACY_PARAMS:
        rec.meta["params"].pop(k)  # a recording from before these parameters
    res = replay(run, rec=rec)
    assert res.identical, res.max_diff
