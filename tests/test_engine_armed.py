"""The engine itself refuses what would move armed drives hard (reset, step, scenario, task,
controller), atomically with the arming: the drives' arming path raises the flag in the state
buffer, then syncs; the loop reads the flag between two ticks while it runs commands in order."""

import threading
import time

import numpy as np
import pytest

from app.errors import RiskspaceError
from app.runtime.engine import Engine, EngineConfig
from app.runtime.state_buffer import RobotStateBuffer


def _arm(eng, q):
    """What app.drives.hardware.HardwareInterface.on_activate does to the engine."""
    eng.state_out.set_armed(True)
    return eng.sync_to(q)


def test_the_armed_flag_is_its_own_slot_after_the_seqlocked_state():
    buf = RobotStateBuffer(6)
    buf.write(7, 0.007, np.arange(6.0), -np.arange(6.0), False)
    buf.set_armed(True)
    st = buf.read()
    assert buf.armed and st["tick"] == 7 and st["seq"] % 2 == 0
    np.testing.assert_array_equal(st["q"], np.arange(6.0))
    np.testing.assert_array_equal(st["qd"], -np.arange(6.0))  # the flag is not read as a velocity
    buf.set_armed(False)
    assert not buf.armed and buf.read()["tick"] == 7


def test_while_armed_the_engine_refuses_reset_step_scenario_task_and_controller():
    eng = Engine(EngineConfig(realtime=False, autostart=False))  # headless: commands run in the caller
    q = eng.robot.q_home_rad + 0.05
    _arm(eng, q)
    for call in (lambda: eng.run_action("reset"), lambda: eng.run_action("step", 3),
                 lambda: eng.load_scenario("exp1"), lambda: eng.set_params({"task": "hold"}),
                 lambda: eng.set_params({"controller": "tj"})):
        with pytest.raises(RiskspaceError, match="disarm first"):
            call()
    assert eng.k == 0 and np.array_equal(eng.q, q) and eng.params["controller"] == "vic"
    eng.run_action("start")  # what does not jump stays allowed
    eng.run_action("pause")
    eng.set_params({"k_r": 300.0})
    eng.state_out.set_armed(False)  # disarmed: all of it works again
    assert eng.run_action("step", 2)["tick"] == 2
    eng.run_action("reset")
    assert eng.k == 0 and np.array_equal(eng.q, eng.robot.q_home_rad)


@pytest.mark.realtime
def test_arming_races_resets_and_none_lands_after_the_sync():
    """A client hammers reset (and step) while the drives arm: every reset either ran before the
    sync (which then overrides it) or is refused; after the sync the arm stays where the drives
    are. Without the engine's guard the resets that follow the sync put it back home."""
    eng = Engine(EngineConfig(realtime=True, autostart=False))
    eng.start()
    try:
        for trial in range(8):
            eng.state_out.set_armed(False)
            eng.run_action("reset")
            stop, refused = threading.Event(), []

            def hammer():
                while not stop.is_set():
                    for action, arg in (("reset", None), ("step", 500)):
                        try:
                            eng.run_action(action, arg)
                        except RiskspaceError as exc:
                            refused.append(str(exc))

            t = threading.Thread(target=hammer)
            t.start()
            time.sleep(0.002 * (trial + 1))  # the arming lands at different moments of the hammering
            q_drives = eng.robot.q_home_rad + 0.02 * (trial + 1)
            synced = _arm(eng, q_drives)
            time.sleep(0.05)
            stop.set()
            t.join(10)
            st = eng.robot_state()
            assert refused and all("disarm first" in why for why in refused)
            assert st["tick"] == synced["tick"], f"trial {trial}: the loop moved on after the sync"
            np.testing.assert_array_equal(st["q"], q_drives)  # no reset, no steps after the sync
    finally:
        eng.stop()


@pytest.mark.realtime
def test_steps_in_progress_end_when_the_drives_arm():
    eng = Engine(EngineConfig(realtime=True, autostart=False))
    eng.start()
    try:
        out = {}
        t = threading.Thread(target=lambda: out.update(eng.run_action("step", 10_000)))
        t.start()
        time.sleep(0.02)  # the loop works the steps off 50 per iteration
        q_drives = eng.robot.q_home_rad + 0.03
        synced = _arm(eng, q_drives)
        t.join(10)
        assert out["stepping"] == 0 and out["tick"] < 10_000  # cut short, the caller released
        time.sleep(0.02)
        st = eng.robot_state()
        assert st["tick"] == synced["tick"]
        np.testing.assert_array_equal(st["q"], q_drives)
    finally:
        eng.stop()


@pytest.mark.realtime
def test_the_flag_reaches_the_loop_in_its_own_process():
    """serve's engine runs in a child process: the drives (in the server's process) raise the flag
    in the shared state buffer, and the child's loop refuses."""
    from app.runtime.process import EngineProcess

    eng = EngineProcess(EngineConfig(realtime=True, autostart=False))
    try:
        q = [float(x) + 0.01 for x in eng.robot.q_home_rad]
        eng.state_out.set_armed(True)
        assert eng.sync_to(q)["q"] == q
        with pytest.raises(RiskspaceError, match="disarm first"):
            eng.run_action("reset")
        with pytest.raises(RiskspaceError, match="disarm first"):
            eng.load_scenario("exp1")
        np.testing.assert_array_equal(eng.robot_state()["q"], q)
        eng.state_out.set_armed(False)
        assert eng.run_action("reset")["tick"] == 0
    finally:
        eng.stop()
