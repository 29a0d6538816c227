"""RobotModel: the NTU arm loaded with pinocchio, its capsules, self pairs and joint limits.

Kinematics, Jacobians and their time variation come from pinocchio
(``computeJointJacobiansTimeVariation``); nothing here chains transforms by hand.

Frames and conventions: every Jacobian is pinocchio's ``WORLD`` Jacobian ``J_world`` (6 x n,
rows ``[v_O; omega]``, ``v_O`` the velocity of the body point at the world origin). For a point
``p`` fixed on link i the linear velocity is ``v_p = v_O + omega x p`` and, for the drift term,
``d/dt(J_p) qd = a_O + alpha x p + omega x v_p`` with ``[a_O; alpha] = dJ_world qd``. The arm is a
serial chain, so link i moves with joints 1..i only: its twist is the cumulative sum of the first
i columns of ``J_world * qd``.
"""

from __future__ import annotations

import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from app.errors import ConfigError
from app.geometry.vec import cross
from app.robot._kernels import link_kernel, tool_kernel
from app.robot.dh import DESCRIPTION_DIR, DHTable, load_dh

URDF_FILE = DESCRIPTION_DIR / "ntu_arm.urdf"
SRDF_FILE = DESCRIPTION_DIR / "ntu_arm.srdf"
CAPSULE_FILE = DESCRIPTION_DIR / "ntu_arm.capsules.toml"
TOOL_FRAME = "tool"


@dataclass(frozen=True)
class RobotCapsules:
    """Robot capsules in their link frames. ``link[c]`` is the link index (0 = fixed base)."""

    names: tuple[str, ...]
    link: np.ndarray  # (C,) int
    a_link_m: np.ndarray  # (C, 3)
    b_link_m: np.ndarray  # (C, 3)
    radius_m: np.ndarray  # (C,)
    self_pairs: np.ndarray  # (P, 2) int, capsule index pairs checked for self collision
    #: (C,) bool: some joint moves the capsule. False for the base's and for a capsule that sits on
    #: the axes of every joint that moves its link (the shoulder sphere on joint 1's axis): such
    #: geometry is fixed like the pedestal, its distance gradient is identically zero.
    movable: np.ndarray | None = None


@dataclass(frozen=True)
class Kinematics:
    """One evaluation of the arm's kinematics at (q, qd). Index 0 of the link arrays is the base."""

    q: np.ndarray
    qd: np.ndarray
    R_world_link: np.ndarray  # (n+1, 3, 3)
    p_world_link: np.ndarray  # (n+1, 3)
    J_world: np.ndarray  # (6, n) WORLD Jacobian of the last link (serial chain: columns 1..n)
    dJ_world: np.ndarray  # (6, n) its time variation
    V_world_link: np.ndarray  # (n+1, 6) WORLD twist [v_O, omega] of each link
    A_world_link: np.ndarray  # (n+1, 6) drift dJ_link qd of each link


class RobotModel:
    """The NTU arm: pinocchio model/data, capsules, self pairs, limits (robot_description/)."""

    def __init__(
        self,
        urdf: Path = URDF_FILE,
        srdf: Path = SRDF_FILE,
        capsules: Path = CAPSULE_FILE,
        dh: DHTable | None = None,
    ):
        try:
            self.model = pin.buildModelFromUrdf(str(urdf))
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"cannot load URDF {urdf}: {exc}") from exc
        self.data = self.model.createData()
        self.dh = dh or load_dh()
        self.n = self.model.nv
        if self.n != self.dh.n:
            raise ConfigError(f"URDF has {self.n} joints, DH table {self.dh.n}: regenerate the URDF")
        self.joint_names = tuple(self.model.names[1:])
        self.q_min_rad = np.array(self.model.lowerPositionLimit, dtype=float)
        self.q_max_rad = np.array(self.model.upperPositionLimit, dtype=float)
        self.v_max_rad_s = np.array(self.model.velocityLimit, dtype=float)
        self.a_max_rad_s2 = np.array([j.a_max_rad_s2 for j in self.dh.joints])
        self.tool_frame_id = self.model.getFrameId(TOOL_FRAME)
        tool = self.model.frames[self.tool_frame_id]
        if tool.parentJoint != self.n:
            raise ConfigError("tool frame must be on the last link")
        self.p_last_tool_m = np.array(tool.placement.translation)
        self.R_last_tool = np.ascontiguousarray(tool.placement.rotation)
        self.capsules = _load_capsules(self.model, capsules, srdf)
        # support[i, k]: joint k moves link i (serial chain)
        self.support = np.tri(self.n + 1, self.n, -1, dtype=bool)
        self._eye = np.eye(3)
        self.capsules = replace(self.capsules, movable=self._movable_capsules())

    def _movable_capsules(self) -> np.ndarray:
        """A capsule is movable iff its end points move for some q (checked on a fixed sample of
        configurations inside the limits: a point on an axis stays put for every q)."""
        rng = np.random.default_rng(0)
        z = np.zeros(self.n)
        ends = []
        for _ in range(8):
            q = rng.uniform(self.q_min_rad, self.q_max_rad)
            a, b = self.capsules_world(self.kinematics(q, z))
            ends.append(np.hstack([a, b]))
        ends = np.array(ends)
        return np.ptp(ends, axis=0).max(axis=1) > 1e-9

    # ------------------------------------------------------------------ kinematics
    def pinocchio_terms(self, q: np.ndarray, qd: np.ndarray):
        """pinocchio's placements (n+1, 4, 4), WORLD Jacobian and its time variation at (q, qd)."""
        data = self.data
        pin.computeJointJacobiansTimeVariation(self.model, data, q, qd)
        return np.array([M.homogeneous for M in data.oMi.tolist()]), data.J, data.dJ

    def kinematics(self, q: np.ndarray, qd: np.ndarray) -> Kinematics:
        """FK, ``J_world``, ``dJ_world`` and per-link twists/drifts at (q, qd)."""
        H, J_pin, dJ_pin = self.pinocchio_terms(q, qd)  # oMi[0] is the universe (identity)
        R, p, J, dJ, V, A = link_kernel(H, J_pin, dJ_pin, qd)
        return Kinematics(q, qd, R, p, J, dJ, V, A)

    def capsules_world(self, kin: Kinematics) -> tuple[np.ndarray, np.ndarray]:
        """Capsule end points in the world frame, (C, 3) each."""
        c = self.capsules
        R = kin.R_world_link[c.link]
        t = kin.p_world_link[c.link]
        a = np.einsum("cij,cj->ci", R, c.a_link_m) + t
        b = np.einsum("cij,cj->ci", R, c.b_link_m) + t
        return a, b

    def tool(self, kin: Kinematics) -> "ToolState":
        """Tool point position, rotation, 6 x n WORLD-aligned Jacobian at the tool point and drift
        (compiled; :meth:`tool_numpy` is the same in numpy and the test oracle)."""
        return ToolState(*tool_kernel(kin.R_world_link[self.n], kin.p_world_link[self.n], self.p_last_tool_m,
                                       self.R_last_tool, kin.J_world, kin.V_world_link[self.n], kin.A_world_link[self.n]))

    def tool_numpy(self, kin: Kinematics) -> "ToolState":
        R6 = kin.R_world_link[self.n]
        x = R6 @ self.p_last_tool_m + kin.p_world_link[self.n]
        J = kin.J_world
        Jv = J[:3] - cross(x[None, :], J[3:].T).T  # v_x = v_O + w x x  =>  J_lin - [x]x J_ang
        J_x = np.vstack([Jv, J[3:]])
        V = kin.V_world_link[self.n]
        A = kin.A_world_link[self.n]
        v = V[:3] + cross(V[3:], x)
        a_drift = A[:3] + cross(A[3:], x) + cross(V[3:], v)
        return ToolState(x, R6 @ self.R_last_tool, J_x, v, V[3:].copy(), a_drift, A[3:].copy())

    def position_ik(self, x_target_m, q_init, iters: int = 200, damping: float = 1e-3) -> np.ndarray:
        """Joint pose whose tool point is at ``x_target_m`` (damped least squares from ``q_init``;
        the minimum-norm step keeps the pose near ``q_init``). Raises ConfigError if unreachable."""
        q = np.array(q_init, dtype=float)
        zero = np.zeros(self.n)
        for _ in range(iters):
            tool = self.tool(self.kinematics(q, zero))
            e = np.asarray(x_target_m, float) - tool.x_m
            if np.linalg.norm(e) < 1e-10:
                return q
            J = tool.J_x[:3]
            q = self.clamp_q(q + J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(3), e))
        raise ConfigError(f"position_ik: {x_target_m} not reached (residual {np.linalg.norm(e):.3g} m)")

    def clamp_q(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.q_min_rad, self.q_max_rad)

    @cached_property
    def q_home_rad(self) -> np.ndarray:
        """A comfortable working pose: upper arm forward, elbow bent, hand pointing forward."""
        return np.array([0.0, 0.6, 0.0, 1.2, 0.0, 0.3])


@dataclass(frozen=True)
class ToolState:
    x_m: np.ndarray  # (3,) tool point, world
    R_world_tool: np.ndarray  # (3, 3)
    J_x: np.ndarray  # (6, n) [linear at the tool point; angular], world-aligned
    v_m_s: np.ndarray  # (3,)
    omega_rad_s: np.ndarray  # (3,)
    a_drift_m_s2: np.ndarray  # (3,) dJ_lin qd at the tool point
    alpha_drift_rad_s2: np.ndarray  # (3,)


def _load_capsules(model: pin.Model, capsule_file: Path, srdf_file: Path) -> RobotCapsules:
    try:
        raw = tomllib.loads(Path(capsule_file).read_text())["capsule"]
    except (OSError, KeyError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read capsule file {capsule_file}: {exc!r}") from exc
    link_index = {"base_link": 0}
    for jid in range(1, model.njoints):
        for f in model.frames:
            if f.type == pin.FrameType.BODY and f.parentJoint == jid and f.placement.isIdentity():
                link_index[f.name] = jid
    names, link, a, b, r = [], [], [], [], []
    for k, c in enumerate(raw):
        if c["link"] not in link_index:
            raise ConfigError(f"capsule {k}: unknown link {c['link']!r}; links: {sorted(link_index)}")
        names.append(f"{c['link']}#{sum(1 for n in names if n.startswith(c['link'] + '#'))}")
        link.append(link_index[c["link"]])
        a.append(c["a_m"])
        b.append(c["b_m"])
        r.append(float(c["radius_m"]))
    link_arr = np.array(link, dtype=np.int64)
    try:
        root = ET.parse(srdf_file).getroot()
    except (OSError, ET.ParseError) as exc:
        raise ConfigError(f"cannot read SRDF {srdf_file}: {exc}") from exc
    disabled = {
        frozenset((e.get("link1"), e.get("link2"))) for e in root.iter("disable_collisions")
    }
    link_name = {v: k for k, v in link_index.items()}
    pairs = []
    for i in range(len(raw)):
        for j in range(i + 1, len(raw)):
            li, lj = link_arr[i], link_arr[j]
            if li == lj or frozenset((link_name[li], link_name[lj])) in disabled:
                continue
            pairs.append((i, j))
    return RobotCapsules(
        names=tuple(names),
        link=link_arr,
        a_link_m=np.array(a, dtype=float),
        b_link_m=np.array(b, dtype=float),
        radius_m=np.array(r),
        self_pairs=np.array(pairs, dtype=np.int64).reshape(-1, 2),
    )
