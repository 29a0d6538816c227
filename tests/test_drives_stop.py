"""Stopping every axis at once, the answer timeout, line noise, the clip counter and the drives'
joint limits (DriveStreamer against emulated drives on real pseudo-terminals).

No test here asserts a wall-clock duration: timeouts run on an injectable clock (TestClock) and
the checks are on the order of the events the emulator logged."""

import threading
import time

import numpy as np
import pytest

from app.drives.config import DrivesConfig, JointLimits, StreamConfig
from tests.test_drives_streamer import (JOINTS, TestClock, armed_rig, assert_safe_stop, base, no_rearm, rig,  # noqa: F401
                                        stopped, wait_for)

pytestmark = pytest.mark.realtime  # real sockets, threads, ptys or a browser: run apart (.ci/run)

THREE = ("shoulder_yaw", "elbow", "wrist_pitch")  # three ports, one drive each


def v0s(emu, joint, since):
    return [e for e in emu.entries(joint, "V", since=since) if e.arg == 0]


def no_motion_or_enable_after(emu, joint, t):
    """After the stop's V0 (the first V0 after ``t``) nothing may move or power the axis again."""
    late = [e for e in emu.entries(joint, since=v0s(emu, joint, t)[0].t) if e.cmd in ("LA", "LR", "M", "EN")]
    assert not late, f"{joint} got {[e.text for e in late]} after the stop"


# ------------------------------------------------------------------------------------ stopping
def test_defaults_detect_a_silent_drive_quickly():
    s = StreamConfig()
    assert s.answer_timeout_s <= 0.020  # at 115200 baud: see docs/drives.md for the byte times
    assert s.loop_watchdog_s + s.period_s <= 0.040


@pytest.mark.parametrize("silent", ["shoulder_yaw", "elbow"])  # on the first port, on a middle one
def test_a_silent_drive_never_delays_the_other_axes_v0(rig, silent):
    """The drive dies at the stop: it executes V0 but never answers again. Every other axis must
    get V0 while the silent drive's answer is still being awaited - the streamer's clock is held,
    so a 10 s answer timeout cannot even have been waited for."""
    clock = TestClock()
    emu, eng, s = rig(joints=THREE, stream={"answer_timeout_ms": 10_000.0}, clock=clock)
    s.arm()
    time.sleep(0.1)
    emu.drive(silent).mute_from = "V"  # answers everything up to the stop's V0, then nothing
    clock.set_rate(0.0)
    t0 = time.monotonic()
    threading.Thread(target=s.disarm, daemon=True).start()
    assert wait_for(lambda: all(v0s(emu, j, t0) for j in THREE), 5.0), \
        {j: [e.text for e in emu.entries(j, since=t0)] for j in THREE}
    assert emu.drive(silent).mute  # it received V0 and went silent
    assert s.status()["state"] == "stopping"  # its answer is still awaited ...
    assert not any(emu.entries(j, "DI", since=t0) for j in THREE)  # ... and nothing was disabled yet
    last_v0 = max(v0s(emu, j, t0)[0].t for j in THREE)
    assert not [e for j in THREE for e in emu.entries(j, since=t0) if e.cmd in ("GN", "DI") and e.t < last_v0]  # V0 first
    # the drive recovers (its V0 answer is lost for good); the streamer's clock runs again and jumps
    # past the 10 s: the V0 confirmation is given up, the others come to rest, then DI everywhere
    emu.drive(silent).mute_from, emu.drive(silent).mute = None, False
    clock.set_rate(1.0)
    clock.advance(10.5)
    st = stopped(s, "disarm", timeout=10.0)
    rep = st["last_stop"]["stop_report"]
    assert rep[silent]["V0"].startswith("not confirmed"), rep
    for j in THREE:
        assert_safe_stop(emu, j, after=t0)  # V0, then DI, no motion in between
        no_motion_or_enable_after(emu, j, t0)
        if j != silent:
            assert rep[j] == {"V0": "ok", "rest": True, "DI": "ok"}, rep
    assert rep[silent]["rest"].startswith("unknown") and rep[silent]["DI"] == "ok"  # DI after the whole stopping time
    no_rearm(emu, s, "wrist_pitch")


def test_a_silent_drive_is_detected_at_the_answer_timeout(rig):
    """Detection runs on the streamer's clock: frozen, a mute drive is waited for; moved on by
    the answer timeout, it stops - at exactly that clock time."""
    clock = TestClock()
    # the default answer timeout; the loop watchdog out of the way (this test is about the answers,
    # and a loaded VM stalls the fake engine's thread for longer than 15 ms now and then)
    emu, eng, s = rig(joints=THREE, stream={"answer_timeout_ms": None, "loop_watchdog_ms": 1000.0}, clock=clock)
    timeout = s.config.stream.answer_timeout_s
    assert timeout == StreamConfig().answer_timeout_s
    s.arm()
    clock.set_rate(0.0)
    frozen = clock()
    t0 = time.monotonic()
    emu.drive("elbow").mute = True
    assert wait_for(lambda: emu.entries("elbow", "LA", since=t0), 2.0)  # a setpoint it does not confirm
    time.sleep(0.05)
    assert s.status()["armed"]  # the clock stands still: no answer timeout has passed
    clock.advance(timeout + 0.001)
    assert wait_for(lambda: s.status()["state"] != "armed", 3.0)
    clock.set_rate(1.0)
    st = stopped(s, "drive_timeout")
    assert st["last_stop"]["joint"] == "elbow"
    assert st["last_stop"]["t_decided"] == pytest.approx(frozen + timeout + 0.001, abs=1e-6)
    for j in THREE:
        assert_safe_stop(emu, j, after=t0)
        no_motion_or_enable_after(emu, j, t0)
    no_rearm(emu, s)


def test_noise_on_a_line_stops(rig):
    """Line noise (wrong baud, cable, EMI) around the answers: the line cannot be trusted."""
    emu, eng, s = armed_rig(rig, joints=THREE)
    t0 = time.monotonic()
    emu.drive("elbow").garbage = True
    st = stopped(s, "line_noise")
    assert st["last_stop"]["port"] == s.config.by_joint("elbow").port and "noise" in st["last_stop"]["message"]
    for j in THREE:
        assert_safe_stop(emu, j, after=t0)
        no_motion_or_enable_after(emu, j, t0)
    no_rearm(emu, s)


@pytest.mark.parametrize("fault", ["overtemperature", "unplug"])
def test_every_axis_gets_v0_in_one_round(rig, fault):
    """Whatever the fault, V0 reaches every reachable axis before any other stop command (GN,
    DI) is sent anywhere; DI follows; nothing moves or powers up again."""
    emu, eng, s = armed_rig(rig, joints=THREE)
    t0 = time.monotonic()
    if fault == "unplug":
        emu.unplug(emu.joints["shoulder_yaw"].port)
        reach = ("elbow", "wrist_pitch")
    else:
        emu.drive("shoulder_yaw").overtemperature = True
        reach = THREE
    st = stopped(s, "port_lost" if fault == "unplug" else "drive_error")
    last_v0 = max(v0s(emu, j, t0)[0].t for j in reach)
    after_stop = [e for j in reach for e in emu.entries(j, since=t0) if e.cmd in ("GN", "DI")]
    assert after_stop and min(e.t for e in after_stop) > last_v0
    for j in reach:
        assert_safe_stop(emu, j, after=t0)
        no_motion_or_enable_after(emu, j, t0)
    for j in reach[-2:]:
        assert st["last_stop"]["stop_report"][j] == {"V0": "ok", "rest": True, "DI": "ok"}
    no_rearm(emu, s, "wrist_pitch")


# ------------------------------------------------------------------------------------ clip counter
@pytest.mark.parametrize("late_ms, clipped", [(5, False), (7, False), (40, True)])
def test_clipped_steps_count_only_real_cuts(rig, late_ms, clipped):
    """An engine at exactly the speed limit is never cut, even when the streamer samples it late
    (each robot_state() here is ``late_ms`` of engine time); round-off is not a cut. A stream
    more than four periods late has to cut, and counts it."""
    v = 2.0
    # (engine time runs late_ms / 5 times faster than the drives here: no following-error trip)
    emu, eng, s = rig(fn=lambda t: np.array([0, 0, 0, min(0.8, v * max(0.0, t - 0.05)), 0, 0]), max_speed_rad_s=v,
                      step_ms=late_ms, max_following_error_rad=2.0)
    s.arm()
    assert wait_for(lambda: abs(s.status()["joints"][1]["commanded_rad"] - 0.8) < 1e-9, 5.0), s.status()["last_stop"]
    st = s.status()
    assert (st["clipped_steps"] > 0) == clipped, st["clipped_steps"]
    assert s.clipped_steps == st["clipped_steps"]
    assert st["joints"][1]["clipped_steps"] == st["clipped_steps"] and st["joints"][0]["clipped_steps"] == 0
    assert st["position_clipped_steps"] == 0


def test_positions_outside_the_drive_limits_are_counted(rig):
    emu, eng, s = rig(fn=lambda t: np.array([0, 0, 0, 0.5 if t > 0.05 else 0.0, 0, 0]), max_rad=0.2, step_ms=5)
    s.arm()
    assert wait_for(lambda: abs(s.status()["joints"][1]["commanded_rad"] - 0.2) < 1e-9, 3.0)
    st = s.status()
    assert st["position_clipped_steps"] > 0 and st["joints"][1]["position_clipped_steps"] == st["position_clipped_steps"]


# ------------------------------------------------------------------------------------ joint limits
def test_joint_limits_in_robot_order():
    robot = JointLimits.ntu_arm()
    cfg = DrivesConfig.from_dict({"drive": [base(min_rad=-1.0, max_rad=1.5, max_speed_rad_s=2.0, max_accel_rad_s2=40.0,
                                                 max_decel_rad_s2=30.0),
                                            base(joint="shoulder_yaw", port="/dev/ttyUSB1")]})
    q_min, q_max, v_max, a_max = cfg.joint_limits()
    for x in (q_min, q_max, v_max, a_max):
        assert isinstance(x, np.ndarray) and x.shape == (6,) and x.dtype == float
    e = JOINTS.index("elbow")
    assert (q_min[e], q_max[e], v_max[e], a_max[e]) == (-1.0, 1.5, 2.0, 30.0)  # the tighter of AC and DEC
    y = JOINTS.index("shoulder_yaw")  # a drive with the robot's defaults
    assert (q_min[y], q_max[y], v_max[y], a_max[y]) == (robot.q_min_rad[y], robot.q_max_rad[y], robot.v_max_rad_s[y],
                                                        robot.a_max_rad_s2[y])
    free = [i for i, n in enumerate(JOINTS) if n not in ("elbow", "shoulder_yaw")]
    assert all(q_max[i] == robot.q_max_rad[i] and v_max[i] == robot.v_max_rad_s[i] for i in free)  # no drive: the robot's
    nq_min, nq_max, nv, na = cfg.joint_limits(missing="nan")
    assert all(np.isnan(nv[i]) and np.isnan(nq_min[i]) for i in free) and nv[e] == 2.0
    # the engine takes the tighter of both
    assert np.all(np.fmin(np.array(robot.v_max_rad_s), nv) == v_max)
    with pytest.raises(ValueError):
        cfg.joint_limits(missing="zero")
