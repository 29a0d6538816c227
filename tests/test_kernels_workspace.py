"""The fused tick writes into a preallocated workspace (app.control._kernels.FusedWorkspace):
its layout is consistent, its results never show another tick's numbers, and the tick allocates
a small, fixed number of arrays whatever the number of active rows (no timing here)."""

import numpy as np
import pytest

from app.bench import standard_scene
from app.control.fused._kernels import FusedWorkspace, workspace_fields
from app.control.impedance import VICParams, VirtualImpedance
from app.control.limits import JointLimits
from app.control.ssm import SSMParams
from app.control.tick import ControlTick
from app.geometry.capsules import ObstacleCapsules
from app.risk.space import RiskParams
from app.robot.model import RobotModel
from app.sim.integrator import integrate


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


def _tick(robot, task):
    return ControlTick(robot, VirtualImpedance(VICParams()), task, RiskParams(), limits=JointLimits.of_robot(robot),
                       ssm=SSMParams())


@pytest.mark.parametrize("dims", [(6, 9, 0, 20), (6, 9, 19, 101), (3, 2, 1, 1)])
def test_workspace_views_tile_both_buffers_exactly_with_the_declared_shapes(dims):
    ws = FusedWorkspace(*dims)
    views = ws.views()
    floats, ints = workspace_fields(*dims)
    for buf, fields in ((ws.wf, floats), (ws.wi, ints)):
        at = buf.ctypes.data
        for name, shape in fields:  # in order, back to back, nothing shared, nothing left over
            v = views[name]
            assert v.shape == shape and v.dtype == buf.dtype, name
            assert v.ctypes.data == at, name
            at += v.nbytes
        assert at == buf.ctypes.data + buf.nbytes


def test_a_result_is_its_own_tick_and_a_stale_read_raises(robot):
    q, obs, task = standard_scene(robot)
    tick, fresh = _tick(robot, task), _tick(robot, task)
    qd = np.zeros(robot.n)
    dt = 1e-3
    first = tick(q, qd, obs, 0.0, dt)
    kept = tick(q, qd, obs, 0.0, dt).detach()
    q2, qd2 = integrate(q, qd, first.qdd_rad_s2, dt)
    stale = tick(q2, qd2, obs, dt, dt)
    tick(q2 + 0.01, qd2, obs, 2 * dt, dt)  # overwrites the workspace
    with pytest.raises(RuntimeError, match="detach"):
        _ = stale.risk
    # the detached result equals a fresh tick object's at the same state
    ref = fresh(q, qd, obs, 0.0, dt)
    assert kept.risk.m == ref.risk.m > 0
    for f in ("r_plus", "J", "drift", "x_robot_m", "d_cart_m"):
        np.testing.assert_array_equal(getattr(kept.risk, f), getattr(ref.risk, f), err_msg=f)
    np.testing.assert_array_equal(kept.out.sigma, ref.out.sigma)
    np.testing.assert_array_equal(kept.task.qdd_o, ref.task.qdd_o)
    np.testing.assert_array_equal(kept.tool.J_x, ref.tool.J_x)
    assert kept.summary() == ref.summary()
    # the command is the result's own array, not a workspace view
    before = first.qdd_rad_s2.copy()
    tick(q2 - 0.02, qd2, obs, 3 * dt, dt)
    np.testing.assert_array_equal(first.qdd_rad_s2, before)


def test_the_fused_tick_allocates_a_fixed_few_arrays(robot):
    """numba's runtime counts every array it allocates (arguments wrapped included): per tick the
    count is the same with 0 or 6 active rows and far below the ~80 the tick used to allocate."""
    from numba.core.runtime import _nrt_python, rtsys

    _nrt_python.memsys_enable_stats()
    try:
        q, obs, task = standard_scene(robot)
        tick = _tick(robot, task)
        qd = np.zeros(robot.n)
        far = ObstacleCapsules.spheres(np.tile([5.0, 0.0, 1.0], (obs.count, 1)), 0.05)  # same table, no rows
        counts = {}
        for name, o in (("near", obs), ("far", far)):
            tick(q, qd, o, 0.0, 1e-3)
            s0 = rtsys.get_allocation_stats()
            res = None
            for _ in range(20):
                res = tick(q, qd, o, 0.0, 1e-3)
            s1 = rtsys.get_allocation_stats()
            counts[name] = ((s1.alloc - s0.alloc) / 20, res.summary())
        per_tick = counts["near"][0]
        assert tick(q, qd, obs, 0.0, 1e-3).risk.m > 0 and tick(q, qd, far, 0.0, 1e-3).risk.m == 0
        assert per_tick <= 70, counts  # 39 argument arrays wrapped + the SVD's and the link/tool kernels' few
        assert counts["far"][0] <= per_tick
    finally:
        _nrt_python.memsys_disable_stats()


def test_closed_loop_tail_is_the_integrator_and_the_reports_numpy_measures():
    """app.sim._kernels.closed_loop_tail against integrate + the numpy statements of
    ReportAccumulator.add/add_safety, bit for bit, NaN included (np.max propagates it)."""
    from app.sim._kernels import closed_loop_tail
    from app.sim.report import ReportAccumulator

    rng = np.random.default_rng(3)
    n = 6
    q_min, q_max = -np.ones(n), np.ones(n)
    v_max, a_max = rng.uniform(1, 3, n), rng.uniform(5, 20, n)
    fast, slow = ReportAccumulator(1e-3, v_max, a_max), ReportAccumulator(1e-3, v_max, a_max)
    for trial in range(300):
        q, qd, qdd = rng.uniform(-1.1, 1.1, n), rng.normal(0, 2, n), rng.normal(0, 20, n)
        if trial % 50 == 7:
            qdd[trial % n] = np.nan
        q1, qd1 = integrate(q, qd, qdd, 1e-3, q_min, q_max)
        f1, fd1, speed, accel, sr, ar = closed_loop_tail(q, qd, qdd, 1e-3, q_min, q_max, True, fast.inv_v_max,
                                                         fast.inv_a_max)
        np.testing.assert_array_equal(f1, q1)
        np.testing.assert_array_equal(fd1, qd1)
        np.testing.assert_array_equal([speed, accel, sr, ar], [np.sqrt(qd @ qd), np.max(np.abs(qdd)),
                                                               np.max(np.abs(qd1) * fast.inv_v_max),
                                                               np.max(np.abs(qdd) * fast.inv_a_max)])
        summary = (rng.uniform(-0.1, 1), rng.uniform(0, 1), rng.uniform(0, 2), rng.uniform(0, 0.3))
        slow.add(trial % 4, summary, qd, qdd, False)
        slow.add_safety(qd1, qdd, summary[0], 0.4, rng.uniform(-0.1, 1), bool(trial % 3))
    # the same sequence through the measured entry points gives the same report
    rng = np.random.default_rng(3)
    rng.uniform(1, 3, n), rng.uniform(5, 20, n)  # the limits drawn above
    for trial in range(300):
        q, qd, qdd = rng.uniform(-1.1, 1.1, n), rng.normal(0, 2, n), rng.normal(0, 20, n)
        if trial % 50 == 7:
            qdd[trial % n] = np.nan
        _, _, speed, accel, sr, ar = closed_loop_tail(q, qd, qdd, 1e-3, q_min, q_max, True, fast.inv_v_max,
                                                      fast.inv_a_max)
        summary = (rng.uniform(-0.1, 1), rng.uniform(0, 1), rng.uniform(0, 2), rng.uniform(0, 0.3))
        fast.add_measured(trial % 4, summary, speed, accel, False)
        fast.add_safety_measured(sr, ar, summary[0], 0.4, rng.uniform(-0.1, 1), bool(trial % 3))
    assert fast.report() == slow.report()
    # without limits the ratios are 0 and the joints run free
    _, _, _, _, sr, ar = closed_loop_tail(q, qd, qdd, 1e-3, np.zeros(0), np.zeros(0), False, np.zeros(0), np.zeros(0))
    assert sr == ar == 0.0
