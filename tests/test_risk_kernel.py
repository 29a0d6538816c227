"""The compiled risk-space kernel equals the numpy oracle (and coal's distances)."""

import numpy as np
import pytest

from app.backend import Backend
from app.risk.space import RiskParams, RiskSpace
from app.robot.model import RobotModel
from tests.test_risk import _scene

FIELDS = ("closest_distance_m", "pair", "kind", "r", "r_plus", "dphi", "J_r", "J", "drift", "w", "r_plus_dot", "x_robot_m", "x_other_m", "d_cart_m", "d_joint_rad", "closest_grad_d")


@pytest.fixture(scope="module")
def robot():
    return RobotModel()


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("phi_preset", ["paper", "cubic"])
def test_numba_kernel_matches_numpy_oracle(robot, moving, phi_preset):
    fast, ref = RiskSpace(robot, Backend.NUMBA), RiskSpace(robot, Backend.NUMPY)
    params = RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4, phi=phi_preset, obstacle_velocity=moving)
    rows = 0
    for seed in range(60):
        q, qd, _, obs = _scene(robot, seed, moving=moving)
        kin = robot.kinematics(q, qd)
        a, b = fast.evaluate(kin, obs, params), ref.evaluate(kin, obs, params)
        for f in FIELDS:
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-12, atol=1e-12, err_msg=f)
        assert a.min_obstacle_distance_m == pytest.approx(b.min_obstacle_distance_m, abs=1e-14)
        assert a.min_self_distance_m == pytest.approx(b.min_self_distance_m, abs=1e-14)
        rows += a.m
    assert rows > 500


def test_coal_engine_matches(robot):
    ref, co = RiskSpace(robot, Backend.NUMPY), RiskSpace(robot, Backend.COAL)
    params = RiskParams(dbar_C_m=0.6, dbar_self_m=0.4, dbar_J_rad=1.4)
    for seed in range(20):
        q, qd, _, obs = _scene(robot, seed)
        kin = robot.kinematics(q, qd)
        a, b = co.evaluate(kin, obs, params), ref.evaluate(kin, obs, params)
        np.testing.assert_allclose(a.d_cart_m, b.d_cart_m, atol=1e-9)
        np.testing.assert_array_equal(a.pair, b.pair)
        np.testing.assert_allclose(a.J, b.J, atol=1e-7)
        np.testing.assert_allclose(a.drift, b.drift, rtol=1e-6, atol=1e-6)


def test_no_obstacles_and_unknown_backend(robot):
    from app.errors import ParamError
    from app.geometry.capsules import ObstacleCapsules

    rs = RiskSpace(robot)
    st = rs.evaluate(robot.kinematics(robot.q_home_rad, np.zeros(6)), ObstacleCapsules.empty(), RiskParams())
    assert st.m == 0 and st.min_obstacle_distance_m == np.inf
    with pytest.raises(ParamError, match="numba, numpy, coal"):
        Backend.parse("gpu")
    assert Backend.parse("numpy") is Backend.NUMPY
    with pytest.raises(ParamError, match="backend"):  # classes take the enum, not a string
        RiskSpace(robot, "numpy")


def test_numba_cache_key_finds_every_kernel_and_the_constants_it_imports():
    """app._numba_cache hashes each ``**/_kernels.py`` (found by glob) and the oracle modules whose
    constants they freeze; compiled code lives only in ``_kernels.py`` files."""
    import re

    from app._numba_cache import ROOT, kernel_sources

    found = {str(p.relative_to(ROOT)) for p in kernel_sources()}
    kernels = {str(p.relative_to(ROOT)) for p in ROOT.rglob("_kernels.py")}
    assert kernels >= {"geometry/_kernels.py", "risk/_kernels.py", "control/_kernels.py", "robot/_kernels.py",
                       "sim/_kernels.py"}
    assert kernels <= found
    assert {"geometry/distance.py", "risk/shaping.py", "risk/space.py", "control/impedance.py", "control/tasks.py",
            "control/limits.py", "control/regions.py"} <= found
    for p in ROOT.rglob("*.py"):
        if p.name != "_kernels.py":
            assert not re.search(r"^[ \t]*@njit", p.read_text(), re.M), f"{p}: compiled code belongs in a _kernels.py"
