"""Kinect joint maps and the bones that become capsules (the human model's geometry).

Three sensors, each with its SDK's joint order (the order of ``joints`` in a ``skel/1`` frame):

* ``kinect_v1`` -- NUI_SKELETON_POSITION_INDEX, 20 joints, 19 bones;
* ``kinect_v2`` -- Kinect for Windows v2 ``JointType``, 25 joints, 24 bones (the SDK's
  parent/child tree: SpineBase -> SpineMid -> SpineShoulder -> Neck -> Head, arms hang off
  SpineShoulder, legs off SpineBase, HandTip off Hand, Thumb off Wrist);
* ``azure_kinect`` -- ``k4abt_joint_id_t`` (Body Tracking SDK), 32 joints, 26 bones: the SDK's
  31-edge hierarchy minus the five face edges HEAD -> NOSE/EYE_*/EAR_*. The face points lie
  within ~0.1 m of HEAD (the head centre; the nose tip is the farthest, at about the capsule's
  0.11 m radius), so they add no real volume; they are still parsed and filtered, they just
  do not become capsules (SensorMap.skipped). A
  frame where HEAD is not tracked but the face points are loses the head capsule (the NECK
  end is still covered by the neck/torso capsules).

Each bone is ``(joint a, joint b, limb class)`` with ``a`` the parent; the limb class picks a
radius from :data:`DEFAULT_RADII_M` (every one can be overridden per model).

Radii [m]: half the typical breadth (or circumference / pi / 2) of the segment for a large
adult (about the 90th-95th percentile of ISO 7250 / NASA-STD-3000 style anthropometric tables),
rounded up, so that the capsule between the two joint centres envelopes the segment's flesh:

* torso 0.15 -- chest depth ~0.25-0.28 m and half shoulder breadth covered by the spine capsule
  plus the shoulder capsules; the spine joints sit near the back, hence more than half depth;
* head 0.11 -- head length ~0.20 m, height vertex-to-chin ~0.23 m, around the head centre;
* neck 0.07 -- neck circumference ~0.40 m (v2 / Azure only, which have a Neck joint);
* shoulder 0.06 -- clavicle/shoulder segment, deltoid thickness;
* upper_arm 0.05, forearm 0.04, hand 0.05 -- arm circumferences ~0.33 m / ~0.28 m; the hand
  capsule is fattened to cover fingers spread around the Wrist-Hand (-HandTip, Thumb) bones;
* pelvis 0.09 -- hip joints to pelvis centre;
* thigh 0.08, shank 0.055 -- thigh ~0.55-0.60 m, calf ~0.37-0.40 m circumference;
* foot 0.05 -- ankle-to-toe bone, foot height ~0.07-0.08 m.

The joint positions themselves carry a few cm of error (Kinect v1/v2 ~2-5 cm, Azure ~1-3 cm),
which is handled by the human model's inferred-joint margin and the controller's own
distance margins, not by these radii.
"""

from __future__ import annotations

from dataclasses import dataclass

# ------------------------------------------------------------------------------- Kinect v1
KINECT_V1_JOINTS = (
    "HipCenter", "Spine", "ShoulderCenter", "Head",
    "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight",
    "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
    "HipRight", "KneeRight", "AnkleRight", "FootRight",
)

# (joint a, joint b, limb class)
KINECT_V1_BONES = (
    ("HipCenter", "Spine", "torso"),
    ("Spine", "ShoulderCenter", "torso"),
    ("ShoulderCenter", "Head", "head"),
    ("ShoulderCenter", "ShoulderLeft", "shoulder"),
    ("ShoulderLeft", "ElbowLeft", "upper_arm"),
    ("ElbowLeft", "WristLeft", "forearm"),
    ("WristLeft", "HandLeft", "hand"),
    ("ShoulderCenter", "ShoulderRight", "shoulder"),
    ("ShoulderRight", "ElbowRight", "upper_arm"),
    ("ElbowRight", "WristRight", "forearm"),
    ("WristRight", "HandRight", "hand"),
    ("HipCenter", "HipLeft", "pelvis"),
    ("HipLeft", "KneeLeft", "thigh"),
    ("KneeLeft", "AnkleLeft", "shank"),
    ("AnkleLeft", "FootLeft", "foot"),
    ("HipCenter", "HipRight", "pelvis"),
    ("HipRight", "KneeRight", "thigh"),
    ("KneeRight", "AnkleRight", "shank"),
    ("AnkleRight", "FootRight", "foot"),
)

# ------------------------------------------------------------------------------- Kinect v2
KINECT_V2_JOINTS = (
    "SpineBase", "SpineMid", "Neck", "Head",
    "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
    "ShoulderRight", "ElbowRight", "WristRight", "HandRight",
    "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
    "HipRight", "KneeRight", "AnkleRight", "FootRight",
    "SpineShoulder", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight",
)

KINECT_V2_BONES = (
    ("SpineBase", "SpineMid", "torso"),
    ("SpineMid", "SpineShoulder", "torso"),
    ("SpineShoulder", "Neck", "neck"),
    ("Neck", "Head", "head"),
    ("SpineShoulder", "ShoulderLeft", "shoulder"),
    ("ShoulderLeft", "ElbowLeft", "upper_arm"),
    ("ElbowLeft", "WristLeft", "forearm"),
    ("WristLeft", "HandLeft", "hand"),
    ("HandLeft", "HandTipLeft", "hand"),
    ("WristLeft", "ThumbLeft", "hand"),
    ("SpineShoulder", "ShoulderRight", "shoulder"),
    ("ShoulderRight", "ElbowRight", "upper_arm"),
    ("ElbowRight", "WristRight", "forearm"),
    ("WristRight", "HandRight", "hand"),
    ("HandRight", "HandTipRight", "hand"),
    ("WristRight", "ThumbRight", "hand"),
    ("SpineBase", "HipLeft", "pelvis"),
    ("HipLeft", "KneeLeft", "thigh"),
    ("KneeLeft", "AnkleLeft", "shank"),
    ("AnkleLeft", "FootLeft", "foot"),
    ("SpineBase", "HipRight", "pelvis"),
    ("HipRight", "KneeRight", "thigh"),
    ("KneeRight", "AnkleRight", "shank"),
    ("AnkleRight", "FootRight", "foot"),
)

# ---------------------------------------------------------------------------- Azure Kinect
AZURE_KINECT_JOINTS = (
    "PELVIS", "SPINE_NAVEL", "SPINE_CHEST", "NECK",
    "CLAVICLE_LEFT", "SHOULDER_LEFT", "ELBOW_LEFT", "WRIST_LEFT", "HAND_LEFT", "HANDTIP_LEFT", "THUMB_LEFT",
    "CLAVICLE_RIGHT", "SHOULDER_RIGHT", "ELBOW_RIGHT", "WRIST_RIGHT", "HAND_RIGHT", "HANDTIP_RIGHT", "THUMB_RIGHT",
    "HIP_LEFT", "KNEE_LEFT", "ANKLE_LEFT", "FOOT_LEFT",
    "HIP_RIGHT", "KNEE_RIGHT", "ANKLE_RIGHT", "FOOT_RIGHT",
    "HEAD", "NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT",
)

AZURE_KINECT_BONES = (
    ("PELVIS", "SPINE_NAVEL", "torso"),
    ("SPINE_NAVEL", "SPINE_CHEST", "torso"),
    ("SPINE_CHEST", "NECK", "neck"),
    ("NECK", "HEAD", "head"),
    ("SPINE_CHEST", "CLAVICLE_LEFT", "shoulder"),
    ("CLAVICLE_LEFT", "SHOULDER_LEFT", "shoulder"),
    ("SHOULDER_LEFT", "ELBOW_LEFT", "upper_arm"),
    ("ELBOW_LEFT", "WRIST_LEFT", "forearm"),
    ("WRIST_LEFT", "HAND_LEFT", "hand"),
    ("HAND_LEFT", "HANDTIP_LEFT", "hand"),
    ("WRIST_LEFT", "THUMB_LEFT", "hand"),
    ("SPINE_CHEST", "CLAVICLE_RIGHT", "shoulder"),
    ("CLAVICLE_RIGHT", "SHOULDER_RIGHT", "shoulder"),
    ("SHOULDER_RIGHT", "ELBOW_RIGHT", "upper_arm"),
    ("ELBOW_RIGHT", "WRIST_RIGHT", "forearm"),
    ("WRIST_RIGHT", "HAND_RIGHT", "hand"),
    ("HAND_RIGHT", "HANDTIP_RIGHT", "hand"),
    ("WRIST_RIGHT", "THUMB_RIGHT", "hand"),
    ("PELVIS", "HIP_LEFT", "pelvis"),
    ("HIP_LEFT", "KNEE_LEFT", "thigh"),
    ("KNEE_LEFT", "ANKLE_LEFT", "shank"),
    ("ANKLE_LEFT", "FOOT_LEFT", "foot"),
    ("PELVIS", "HIP_RIGHT", "pelvis"),
    ("HIP_RIGHT", "KNEE_RIGHT", "thigh"),
    ("KNEE_RIGHT", "ANKLE_RIGHT", "shank"),
    ("ANKLE_RIGHT", "FOOT_RIGHT", "foot"),
)

# The SDK hierarchy's face edges, covered by the head capsule (see the module docstring).
AZURE_KINECT_FACE_JOINTS = ("NOSE", "EYE_LEFT", "EAR_LEFT", "EYE_RIGHT", "EAR_RIGHT")

DEFAULT_RADII_M = {
    "torso": 0.15,
    "head": 0.11,
    "neck": 0.07,
    "shoulder": 0.06,
    "upper_arm": 0.05,
    "forearm": 0.04,
    "hand": 0.05,
    "pelvis": 0.09,
    "thigh": 0.08,
    "shank": 0.055,
    "foot": 0.05,
}

LIMB_CLASSES = tuple(DEFAULT_RADII_M)


@dataclass(frozen=True)
class SensorMap:
    """One sensor's joint order and bones, the bones also as index pairs."""

    sensor: str
    joints: tuple[str, ...]  # names in the wire order
    bones: tuple[tuple[int, int], ...]  # (parent index, child index) per bone
    limbs: tuple[str, ...]  # limb class per bone (a DEFAULT_RADII_M key)
    skipped: tuple[str, ...] = ()  # joints parsed and filtered but in no bone

    @property
    def joint_count(self) -> int:
        return len(self.joints)

    @property
    def bone_count(self) -> int:
        return len(self.bones)

    def index(self, joint: str) -> int:
        return self.joints.index(joint)

    def bone_names(self) -> tuple[tuple[str, str], ...]:
        return tuple((self.joints[a], self.joints[b]) for a, b in self.bones)


def _sensor_map(sensor: str, joints, bones, skipped=()) -> SensorMap:
    idx = {n: k for k, n in enumerate(joints)}
    assert len(idx) == len(joints), f"{sensor}: duplicate joint names"
    for a, b, cls in bones:
        assert a in idx and b in idx and cls in DEFAULT_RADII_M, (sensor, a, b, cls)
    used = {n for a, b, _ in bones for n in (a, b)}
    assert used | set(skipped) == set(joints), f"{sensor}: joints in no bone: {set(joints) - used - set(skipped)}"
    return SensorMap(
        sensor=sensor,
        joints=tuple(joints),
        bones=tuple((idx[a], idx[b]) for a, b, _ in bones),
        limbs=tuple(cls for _, _, cls in bones),
        skipped=tuple(skipped),
    )


SENSOR_MAPS: dict[str, SensorMap] = {
    "kinect_v1": _sensor_map("kinect_v1", KINECT_V1_JOINTS, KINECT_V1_BONES),
    "kinect_v2": _sensor_map("kinect_v2", KINECT_V2_JOINTS, KINECT_V2_BONES),
    "azure_kinect": _sensor_map("azure_kinect", AZURE_KINECT_JOINTS, AZURE_KINECT_BONES, AZURE_KINECT_FACE_JOINTS),
}

JOINT_COUNTS: dict[str, int] = {s: m.joint_count for s, m in SENSOR_MAPS.items()}


#: A 1.75 m adult standing upright, facing +x, feet at z = 0 [m], Kinect v1 joint names: the one
#: reference body (the simulated people, app.sim.human, and the intake's flood benchmark).
STANDING_ADULT_V1_M = {
    "HipCenter": (0.0, 0.0, 0.95), "Spine": (0.0, 0.0, 1.15), "ShoulderCenter": (0.0, 0.0, 1.45),
    "Head": (0.0, 0.0, 1.65),
    "ShoulderLeft": (0.0, 0.19, 1.42), "ElbowLeft": (0.0, 0.21, 1.14), "WristLeft": (0.02, 0.21, 0.89),
    "HandLeft": (0.03, 0.21, 0.81),
    "ShoulderRight": (0.0, -0.19, 1.42), "ElbowRight": (0.0, -0.21, 1.14), "WristRight": (0.02, -0.21, 0.89),
    "HandRight": (0.03, -0.21, 0.81),
    "HipLeft": (0.0, 0.09, 0.93), "KneeLeft": (0.01, 0.10, 0.50), "AnkleLeft": (0.0, 0.10, 0.08),
    "FootLeft": (0.12, 0.10, 0.03),
    "HipRight": (0.0, -0.09, 0.93), "KneeRight": (0.01, -0.10, 0.50), "AnkleRight": (0.0, -0.10, 0.08),
    "FootRight": (0.12, -0.10, 0.03),
}
