"""One snapshot (app.runtime.publisher) as Foxglove's own messages: what the 3D panel draws.

Channels (the same in a recording, app.runtime.recording, and live, app.runtime.foxglove_live):

* ``/tf``           ``foxglove.FrameTransforms``: ``world`` -> every link of the arm (the URDF's
  bodies, pinocchio ``oMf`` at the snapshot's q), so the 3D panel has the arm's frame tree;
* ``/scene``        ``foxglove.SceneUpdate``: entities ``robot`` (each capsule as a cylinder between
  its end points plus a sphere at each end), ``human`` (the person's capsules, coloured by the
  largest risk ``r`` (5) of their active pairs: blue when outside every buffer, then green -> red
  as ``r`` goes 0 -> 1), ``risk_lines`` (a line witness point to witness point per active
  robot-obstacle or self pair, coloured by ``r``) and ``target`` (the task's target, tool point);
* ``/joint_states`` ``foxglove.JointStates``: name, position [rad], velocity [rad/s] per joint;
* ``/risk``         JSON, schema :data:`RISK_SCHEMA`: ``||r_+||`` (3), region (25), sigma_min of
  ``J`` (21), the minimum person and self distances, tracking error, SSM speed scale.

Everything is in the robot's base frame ``world`` (metres). Nothing here runs in the control loop:
the recorder's writer thread and the live server's thread call :meth:`FoxgloveScene.messages` at
~``SCENE_HZ``, each with its own pinocchio ``Data``.
"""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    JointState,
    JointStates,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from app.control.regions import REGIONS

SCENE_HZ = 30.0
WORLD = "world"
TOPICS = ("/tf", "/scene", "/joint_states", "/risk")
PROTOBUF_TYPES = {"/tf": FrameTransforms, "/scene": SceneUpdate, "/joint_states": JointStates}

_NUM_OR_NULL = {"type": ["number", "null"]}
RISK_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "riskspace.Risk",
    "description": "The risk of one tick (Lo, Cheng, Huang): numbers Foxglove's plot panel draws",
    "type": "object",
    "properties": {
        "tick": {"type": "integer", "minimum": 0, "description": "control tick k (t = k dt)"},
        "t_s": {"type": "number", "description": "robot time t = k dt [s]"},
        "r_plus_norm": {**_NUM_OR_NULL, "minimum": 0, "description": "||r_+|| over the active pairs, eq. (3); null: no risk evaluated"},
        "region": {"type": "string", "enum": list(REGIONS), "description": "region of the law, eq. (25)"},
        "region_index": {"type": "integer", "minimum": 0, "maximum": len(REGIONS) - 1, "description": "S_o=0, S_Bo=1, S_Bp=2, S_p=3 (plottable)"},
        "sigma_min": {**_NUM_OR_NULL, "minimum": 0, "description": "smallest singular value of the active J, eq. (21); null: no active pair"},
        "min_distance_m": {**_NUM_OR_NULL, "description": "smallest robot-person distance [m]; null: nobody seen"},
        "min_self_distance_m": {**_NUM_OR_NULL, "description": "smallest distance between the arm's own links [m]"},
        "tracking_error_m": {**_NUM_OR_NULL, "minimum": 0, "description": "|x - x_target| of the Cartesian task [m]"},
        "ssm_scale": {"type": "number", "minimum": 0, "maximum": 1, "description": "task speed scale of ISO/TS 15066 SSM"},
        "active_pairs": {"type": "integer", "minimum": 0, "description": "rows of J (pairs inside their buffer)"},
    },
    "required": ["tick", "t_s", "r_plus_norm", "region", "region_index", "sigma_min", "min_distance_m",
                 "min_self_distance_m", "tracking_error_m", "ssm_scale", "active_pairs"],
    "additionalProperties": False,
}
RISK_SCHEMA_BYTES = json.dumps(RISK_SCHEMA).encode()

ROBOT_RGBA = (0.78, 0.80, 0.84, 1.0)
CLEAR_RGBA = (0.35, 0.55, 0.95, 0.55)  # a person's capsule outside every buffer
TARGET_RGBA = (0.1, 0.85, 0.2, 1.0)
TOOL_RGBA = (0.95, 0.75, 0.1, 1.0)


def risk_rgba(r: float, alpha: float = 0.9) -> tuple:
    """Green (r = 0, at the buffer's edge) -> red (r = 1, touching), eq. (5)'s r clipped to [0, 1]."""
    r = min(1.0, max(0.0, float(r)))
    return (r, 1.0 - r, 0.0, alpha)


def z_to(d: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) turning +z onto the unit vector ``d``."""
    w = 1.0 + float(d[2])
    if w < 1e-9:  # d = -z: half a turn about x
        return (1.0, 0.0, 0.0, 0.0)
    x, y = -float(d[1]), float(d[0])  # z x d
    s = np.sqrt(x * x + y * y + w * w)
    return (x / s, y / s, 0.0, w / s)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(int(ns // 1_000_000_000), int(ns % 1_000_000_000))


def _color(rgba) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _pose(p, quat=(0.0, 0.0, 0.0, 1.0)) -> Pose:
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]))


def capsule_primitives(a_m, b_m, radius_m, colors) -> tuple[list, list]:
    """Capsules as (cylinders, spheres): a cylinder of diameter 2 r along each a -> b and one sphere
    per distinct end point, of the largest radius meeting there (the union of capsules that share
    a joint is the same, in fewer primitives). ``colors``: one RGBA per capsule."""
    a_m, b_m = np.asarray(a_m, float).reshape(-1, 3), np.asarray(b_m, float).reshape(-1, 3)
    radius_m = np.ravel(radius_m)
    cyl, ends = [], {}
    for a, b, r, c in zip(a_m, b_m, radius_m, colors):
        d = 2.0 * float(r)
        for p in (a, b):
            key = tuple(np.round(p, 9))
            if key not in ends or ends[key][1] < r:
                ends[key] = (p, float(r), c)
        length = float(np.linalg.norm(b - a))
        if length > 1e-9:
            cyl.append(CylinderPrimitive(pose=_pose(0.5 * (a + b), z_to((b - a) / length)), size=Vector3(x=d, y=d, z=length),
                                         bottom_scale=1.0, top_scale=1.0, color=_color(c)))
    sph = [SpherePrimitive(pose=_pose(p), size=Vector3(x=2 * r, y=2 * r, z=2 * r), color=_color(c)) for p, r, c in ends.values()]
    return cyl, sph


class FoxgloveScene:
    """Snapshot -> ``[(topic, message)]``: protobuf message objects for ``/tf``, ``/scene``,
    ``/joint_states`` and a plain dict (JSON, :data:`RISK_SCHEMA`) for ``/risk``."""

    def __init__(self, robot):
        self.robot = robot
        self._data = robot.model.createData()  # our own: the loop's Data is never touched
        self.links = [(fid, f.name) for fid, f in enumerate(robot.model.frames) if f.type == pin.FrameType.BODY]

    def messages(self, snap: dict, stamp_ns: int) -> list[tuple[str, object]]:
        q = np.asarray(snap["q"], float)
        ts = _stamp(stamp_ns)
        pin.framesForwardKinematics(self.robot.model, self._data, q)
        out = [("/tf", self._tf(ts)), ("/scene", self._scene(snap, ts)), ("/joint_states", self._joints(snap, ts))]
        out.append(("/risk", risk_record(snap)))
        return out

    def _tf(self, ts) -> FrameTransforms:
        tfs = []
        for fid, name in self.links:
            M = self._data.oMf[fid]
            x, y, z, w = pin.Quaternion(M.rotation).coeffs()
            p = M.translation
            tfs.append(FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=name,
                                      translation=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                      rotation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))))
        return FrameTransforms(transforms=tfs)

    def _joints(self, snap, ts) -> JointStates:
        return JointStates(timestamp=ts, joints=[JointState(name=n, position=float(p), velocity=float(v))
                                                 for n, p, v in zip(self.robot.joint_names, snap["q"], snap["qd"])])

    def _scene(self, snap, ts) -> SceneUpdate:
        caps = self.robot.capsules
        oMi = self._data.oMi
        R = np.array([oMi[int(i)].rotation for i in caps.link])
        t = np.array([oMi[int(i)].translation for i in caps.link])
        a = np.einsum("cij,cj->ci", R, caps.a_link_m) + t
        b = np.einsum("cij,cj->ci", R, caps.b_link_m) + t
        active = snap.get("active") or []
        r_of: dict[str, float] = {}
        lines, colors = [], []
        for pair in active:
            if pair.get("x_robot") is None or pair.get("x_other") is None:
                continue  # a joint-limit row: no witness points
            r = float(pair["r"])
            for name in (pair["robot_capsule"], pair["other"]):
                r_of[name] = max(r, r_of.get(name, 0.0))
            lines += [Point3(x=v[0], y=v[1], z=v[2]) for v in (pair["x_robot"], pair["x_other"])]
            colors += [_color(risk_rgba(r, 1.0))] * 2
        rcyl, rsph = capsule_primitives(a, b, caps.radius_m, [ROBOT_RGBA if n not in r_of else risk_rgba(r_of[n], 1.0) for n in caps.names])
        human = snap.get("human") or {}
        labels = human.get("labels") or []
        hcyl, hsph = capsule_primitives(human.get("a", []), human.get("b", []), human.get("radius", []),
                                        [CLEAR_RGBA if n not in r_of else risk_rgba(r_of[n]) for n in labels])
        marks = []
        for key, rgba, d in (("target_m", TARGET_RGBA, 0.03), ("tool_m", TOOL_RGBA, 0.02)):
            if snap.get(key) is not None:
                marks.append(SpherePrimitive(pose=_pose(snap[key]), size=Vector3(x=d, y=d, z=d), color=_color(rgba)))
        meta = [KeyValuePair(key="region", value=str(snap.get("region"))), KeyValuePair(key="tick", value=str(snap.get("tick")))]

        def entity(eid, **prims):
            return SceneEntity(timestamp=ts, frame_id=WORLD, id=eid, **prims)

        line = LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose((0, 0, 0)), thickness=4.0, scale_invariant=True,
                             points=lines, colors=colors, color=_color((1, 0, 0, 1)))
        return SceneUpdate(entities=[
            entity("robot", cylinders=rcyl, spheres=rsph, metadata=meta),
            entity("human", cylinders=hcyl, spheres=hsph),
            entity("risk_lines", lines=[line] if lines else []),
            entity("target", spheres=marks),
        ])


def risk_record(snap: dict) -> dict:
    """The ``/risk`` message of one snapshot (validates against :data:`RISK_SCHEMA`)."""
    region = snap.get("region") or REGIONS[0]
    return {
        "tick": int(snap["tick"]), "t_s": float(snap["t_s"]),
        "r_plus_norm": _num(snap.get("r_plus_norm")), "region": region, "region_index": REGIONS.index(region),
        "sigma_min": _num(snap.get("sigma_min")), "min_distance_m": _num(snap.get("min_distance_m")),
        "min_self_distance_m": _num(snap.get("min_self_distance_m")), "tracking_error_m": _num(snap.get("tracking_error_m")),
        "ssm_scale": float(snap.get("ssm_scale", 1.0)), "active_pairs": len(snap.get("active") or []),
    }


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)
