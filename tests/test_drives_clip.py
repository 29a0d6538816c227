"""Issue 8: what the drives are told is what the controller reasoned about. The engine, run with
the drives file's limits (the tighter ones win), commands steps the streamer never has to cut:
its clip counters stay 0 in every scenario, for every controller."""

from __future__ import annotations

import numpy as np
import pytest

from app.drives.config import DrivesConfig
from app.drives.emulator import DriveEmulator
from app.drives.streamer import bounded_step
from app.runtime.engine import Engine, EngineConfig
from app.sim.scenarios import SCENARIOS


@pytest.fixture(scope="module")
def drives_cfg():
    emu = DriveEmulator.for_joints(None)  # all six joints; the file is read, the ptys are not opened
    # a drives file tighter than the DH table on two joints
    d = emu.config_dict(max_following_error_rad=0.3)
    for drv in d["drive"]:
        if drv["joint"] == "shoulder_pitch":
            drv["max_speed_rad_s"] = 1.5
        if drv["joint"] == "wrist_pitch":
            drv["max_speed_rad_s"] = 2.0
            drv["max_accel_rad_s2"] = 40.0
    return DrivesConfig.from_dict(d)


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("controller", ["vic", "tj", "vl"])
def test_streamer_never_clips_the_engine(drives_cfg, scenario, controller):
    limits = tuple(tuple(map(float, a)) for a in drives_cfg.joint_limits(missing="nan"))
    eng = Engine(EngineConfig(realtime=False, scenario=scenario, joint_limits=limits), {"controller": controller})
    idx = np.array([d.joint_index for d in drives_cfg.drives])
    lo = np.array([d.min_rad for d in drives_cfg.drives])
    hi = np.array([d.max_rad for d in drives_cfg.drives])
    v = np.array([d.max_speed_rad_s for d in drives_cfg.drives])
    assert eng.limits.v_max_rad_s[1] == 1.5 and eng.limits.a_max_rad_s2[5] == 40.0
    period_ticks = int(round(drives_cfg.stream.period_s / eng.dt_s))
    q_cmd = eng.q[idx].copy()
    cuts = pos_cuts = 0
    for _ in range(int(2.5 / drives_cfg.stream.period_s)):
        eng.run_ticks(period_ticks)
        q_cmd, cut, pos_cut = bounded_step(eng.q[idx], q_cmd, lo, hi, v, period_ticks * eng.dt_s)
        cuts += int(cut.any())
        pos_cuts += int(pos_cut.any())
    assert cuts == 0 and pos_cuts == 0
    rep = eng.report()
    assert rep["max_joint_speed_ratio"] <= 1 + 1e-9 and rep["max_joint_accel_ratio"] <= 1 + 1e-9
