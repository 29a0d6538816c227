"""The NTU arm's DH table (robot_description/ntu_arm.dh.toml), the source of truth.

Standard DH (paper §2, Fig. 1): ``T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` with
``theta_i = q_i + offset_i``; link i sits between joint i and joint i+1.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.data import DESCRIPTION_DIR  # the top-level folder, installed as app/robot_description
from app.errors import ConfigError

DH_FILE = DESCRIPTION_DIR / "ntu_arm.dh.toml"


@dataclass(frozen=True)
class DHJoint:
    name: str
    d_m: float
    a_m: float
    alpha_rad: float
    offset_rad: float
    q_min_rad: float
    q_max_rad: float
    v_max_rad_s: float
    a_max_rad_s2: float
    effort_max_nm: float


@dataclass(frozen=True)
class CapsuleSpec:
    link: int  # DH link index (0 = pedestal / base)
    radius_m: float
    sphere: bool = False


@dataclass(frozen=True)
class DHTable:
    name: str
    shoulder_height_m: float
    pedestal_radius_m: float
    pedestal_top_m: float
    joints: tuple[DHJoint, ...]
    capsules: tuple[CapsuleSpec, ...]
    mass_kg: tuple[float, ...]

    @property
    def n(self) -> int:
        return len(self.joints)

    def T_prev_link(self, i: int, theta_rad: float) -> np.ndarray:
        """4x4 ``T_{i-1,i}`` of joint i (1-based, as in the paper)."""
        j = self.joints[i - 1]
        return dh_transform(theta_rad + j.offset_rad, j.d_m, j.a_m, j.alpha_rad)

    def fk(self, q: np.ndarray) -> list[np.ndarray]:
        """``T_world_dh_i`` for i = 0..n by chaining the DH table (used to test the URDF)."""
        T = np.eye(4)
        T[2, 3] = self.shoulder_height_m
        frames = [T.copy()]
        for i in range(1, self.n + 1):
            T = T @ self.T_prev_link(i, float(q[i - 1]))
            frames.append(T.copy())
        return frames


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """``Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def load_dh(path: Path = DH_FILE) -> DHTable:
    try:
        raw = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read DH table {path}: {exc}") from exc
    try:
        base = raw["base"]
        joints = tuple(DHJoint(**{k: (v if k == "name" else float(v)) for k, v in j.items()}) for j in raw["joint"])
        capsules = tuple(CapsuleSpec(**c) for c in raw.get("capsule", []))
        mass = tuple(float(raw["mass_kg"][f"link{i}"]) for i in range(1, len(joints) + 1))
        table = DHTable(
            name=raw["name"],
            shoulder_height_m=float(base["shoulder_height_m"]),
            pedestal_radius_m=float(base["pedestal_radius_m"]),
            pedestal_top_m=float(base["pedestal_top_m"]),
            joints=joints,
            capsules=capsules,
            mass_kg=mass,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"DH table {path} is malformed: {exc!r}") from exc
    for j in table.joints:
        if not j.q_min_rad < j.q_max_rad or j.v_max_rad_s <= 0 or j.a_max_rad_s2 <= 0:
            raise ConfigError(f"joint {j.name}: need q_min < q_max and positive v_max, a_max")
    return table
