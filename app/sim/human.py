"""A parametric standing / reaching human as Kinect-v1 joint positions, and its capsules."""

from __future__ import annotations

import numpy as np

from app.geometry.capsules import ObstacleCapsules
from app.skeleton.joints import DEFAULT_RADII_M, KINECT_V1_BONES, KINECT_V1_JOINTS, STANDING_ADULT_V1_M

# Standing adult (1.75 m), body frame: x forward, y left, z up, origin between the feet.
_STANDING = STANDING_ADULT_V1_M  # body frame: x forward, y left, z up, origin between the feet


def human_joints(position_m, yaw_rad: float = np.pi, reach_right_m=None) -> np.ndarray:
    """(20, 3) Kinect-v1 joint positions in the world frame. ``reach_right_m``: world point the
    right hand reaches toward (the arm straightens toward it, 0.55 m arm length)."""
    J = np.array([_STANDING[name] for name in KINECT_V1_JOINTS], dtype=float)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    J = J @ Rz.T + np.asarray(position_m, float)
    if reach_right_m is not None:
        i = {n: k for k, n in enumerate(KINECT_V1_JOINTS)}
        sh = J[i["ShoulderRight"]]
        d = np.asarray(reach_right_m, float) - sh
        L = np.linalg.norm(d)
        u = d / L if L > 1e-9 else np.array([1.0, 0, 0])
        reach = min(L, 0.55)
        for name, frac in (("ElbowRight", 0.28 / 0.55), ("WristRight", 0.52 / 0.55), ("HandRight", 1.0)):
            J[i[name]] = sh + u * reach * frac
    return J


def joints_to_capsules(joints_m: np.ndarray, joint_velocities_m_s=None, radii_m=None, label: str = "body1") -> ObstacleCapsules:
    """One capsule per Kinect-v1 bone (19), with end-point velocities if given."""
    radii = {**DEFAULT_RADII_M, **(radii_m or {})}
    idx = {n: k for k, n in enumerate(KINECT_V1_JOINTS)}
    ia = [idx[a] for a, _, _ in KINECT_V1_BONES]
    ib = [idx[b] for _, b, _ in KINECT_V1_BONES]
    r = [radii[cls] for _, _, cls in KINECT_V1_BONES]
    v = None if joint_velocities_m_s is None else np.asarray(joint_velocities_m_s, float)
    return ObstacleCapsules.make(
        joints_m[ia], joints_m[ib], r,
        None if v is None else v[ia], None if v is None else v[ib],
        labels=tuple(f"{label}:{a}-{b}" for a, b, _ in KINECT_V1_BONES),
    )
