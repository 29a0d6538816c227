"""A built-in library of human motions for the safety evaluation (``riskspace evaluate``).

Each :class:`Motion` is an *open-loop* list of ``skel/1`` frames (sensor ``kinect_v1``, units
``m``, frame ``robot``: robot base at the origin, x forward, z up; 30 Hz; stamps ``t`` from 0):
it never looks at the robot, so it can be written to an NDJSON file
(``riskspace evaluate --export-motions DIR``), edited, and fed back (``--motions DIR``) with the
same result. Every generator is deterministic (noise comes from RNGs seeded with the frame index
only) and coordinates are rounded to 0.1 mm before anything uses them, so a built-in motion and
its exported file give the same frames bit for bit.

The geometry the motions are designed against (see :mod:`app.sim.scenarios`): the pedestal is a
vertical capsule of radius 0.08 m from the floor to 0.62 m at the origin; the shoulder sphere
(``link1#0``, r 0.07 m) sits at (0, 0, 0.85) on joint 1's axis; upper arm and forearm are 0.30 m,
the hand 0.10 m; at the home pose the elbow is at (0.17, 0, 1.10), the wrist at (0.46, 0, 1.03)
and the tool point at (0.548, 0, 0.979). The Exp-1 task is a 0.2 m equilateral triangle in the
plane x = 0.548 around the home tool point, 1.5 s per edge (:func:`nominal_tool_point`).

Motions (:data:`MOTIONS`, :func:`builtin_motions`), ~8-12 s each:

* ``walk_in_stop`` -- walks in from 2.6 m at 1.2 m/s and stops with the torso ~0.18 m in front
  of the tool; stays.
* ``jab_1ms`` / ``jab_2ms`` -- standing in front, jabs the right hand at the home tool point
  (``jab_1ms``, peak hand speed 1 m/s) or the left hand at the middle of the home forearm
  (``jab_2ms``, 2 m/s), three times, holding each jab 0.4 s.
* ``limb_in_path`` -- from the front-right, rests the right hand on the triangle's lower-right
  corner (in the task path) for ~6 s.
* ``lean_over`` -- stands 1.05 m in front and leans the torso 1.0 rad forward over the arm (the
  head ends ~0.3 m above the wrist), hands on an imaginary table either side of it, for 4 s.
* ``two_people`` -- two people walk in from front-left and front-right and reach for the elbow
  and the tool from both sides, twice.
* ``creep_to_base`` -- creeps at 0.12 m/s straight at the pedestal until the torso axis is
  0.27 m from the pedestal axis (thigh ~0.11 m from the pedestal).
* ``hand_follows_tool`` -- the right hand follows the *nominal* tool path (the triangle as
  recorded, not the arm's actual tool), 0.40 m off closing to 0.16 m (centre to centre), then
  withdraws.
* ``noisy_sensor`` -- a reaching person seen by a bad sensor: 1.5 cm jitter, 8 % dropped
  frames, inferred joints (5 cm extra error), a forearm lost now and then, and a 0.8 s blackout
  (no frames) while the hand moves. The analysis uses the noise-free motion (:attr:`truth`).
* ``appear_inside`` -- nobody (empty frames) for 2.5 s, then a person is suddenly tracked with
  the right hand ~0.15 m from the home forearm (inside the 0.25 m buffer) and pushes it 0.12 m
  closer at 0.3 m/s.
* ``fast_walkby`` -- jogs past at 2 m/s along x = 0.90 m (the near arm swings a few cm from the
  tool at the home pose), and back.
* ``crouch_pedestal`` -- walks to the front-right of the pedestal and crouches there (hips down
  0.45 m, leaning in), reaching for the floor beside the pedestal; the knee comes within
  ~0.06 m of it.
* ``stand_far`` -- the control case: stands 1.5 m in front and waves.

Whether each motion is physically avoidable is computed in :mod:`app.sim.avoidability`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from app.errors import ParamError
from app.sim.human import human_joints
from app.sim.scenarios import min_jerk, person_pose
from app.skeleton.frame import INFERRED, NOT_TRACKED, TRACKED, Body, SkeletonFrame
from app.skeleton.joints import KINECT_V1_JOINTS

RATE_HZ = 30.0
SENSOR = "kinect_v1"
ROUND_DECIMALS = 4  # 0.1 mm: files stay small and a re-read file equals the built-in frames
HOME_TOOL_M = np.array([0.548, 0.0, 0.979])
HOME_ELBOW_M = np.array([0.169, 0.0, 1.098])
HOME_WRIST_M = np.array([0.462, 0.0, 1.029])
HEADER_PREFIX = "# riskspace-motion "

_I = {n: k for k, n in enumerate(KINECT_V1_JOINTS)}
_TEMPLATE = human_joints(np.zeros(3), yaw_rad=0.0)  # standing, body frame (x forward, y left)
_UPPER = tuple(_I[n] for n in ("Spine", "ShoulderCenter", "Head", "ShoulderLeft", "ElbowLeft", "WristLeft",
                               "HandLeft", "ShoulderRight", "ElbowRight", "WristRight", "HandRight"))
_L_UPPER = float(np.linalg.norm(_TEMPLATE[_I["ElbowRight"]] - _TEMPLATE[_I["ShoulderRight"]]))
_L_FORE = float(np.linalg.norm(_TEMPLATE[_I["WristRight"]] - _TEMPLATE[_I["ElbowRight"]]))
_L_HAND = float(np.linalg.norm(_TEMPLATE[_I["HandRight"]] - _TEMPLATE[_I["WristRight"]]))


# ------------------------------------------------------------------------------ the motion type
@dataclass(frozen=True)
class Motion:
    """A named, open-loop list of ``skel/1`` frames. ``truth``: the same motion without sensor
    effects (noise, drops, blackout), for the avoidability analysis; None when the frames are
    the truth (every noiseless motion, and motions read from files)."""

    name: str
    description: str
    frames: tuple[SkeletonFrame, ...]
    truth: tuple[SkeletonFrame, ...] | None = field(default=None, repr=False)
    rejected_lines: int = 0  # lines of the source file refused by the skel/1 parser

    @property
    def duration_s(self) -> float:
        return float(self.frames[-1].t_s - self.frames[0].t_s) if self.frames else 0.0

    @property
    def reference_frames(self) -> tuple[SkeletonFrame, ...]:
        return self.truth if self.truth is not None else self.frames

    def cut(self, duration_s: float) -> "Motion":
        """The first ``duration_s`` seconds (tests, quick runs)."""
        t0 = self.frames[0].t_s if self.frames else 0.0
        keep = tuple(f for f in self.frames if f.t_s - t0 <= duration_s + 1e-9)
        truth = None if self.truth is None else tuple(f for f in self.truth if f.t_s - t0 <= duration_s + 1e-9)
        return Motion(self.name, self.description, keep, truth, self.rejected_lines)

    def to_ndjson(self) -> str:
        """A header comment (skipped by every reader) and one compact ``skel/1`` line per frame."""
        head = HEADER_PREFIX + json.dumps({"name": self.name, "description": self.description,
                                           "duration_s": round(self.duration_s, 6)}, sort_keys=True)
        lines = [head] + [json.dumps(f.to_json(), separators=(",", ":")) for f in self.frames]
        return "\n".join(lines) + "\n"

    def write(self, path) -> Path:
        path = Path(path)
        path.write_text(self.to_ndjson())
        return path


def export_motions(directory, motions=None) -> list[Path]:
    """Write ``NAME.ndjson`` for each motion (the built-in library by default) into ``directory``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    return [m.write(d / f"{m.name}.ndjson") for m in (motions if motions is not None else builtin_motions())]


def load_motion(path) -> Motion:
    """A motion from an NDJSON file of ``skel/1`` frames (name: the file's stem, or the header's;
    bad lines are skipped, as every file source does, and counted in ``rejected_lines``)."""
    from app.skeleton.format import RejectCounter
    from app.skeleton.ndjson import read_ndjson

    path = Path(path)
    if not path.is_file():
        raise ParamError("motions", f"{path}: no such file (expected an NDJSON file of skel/1 frames)")
    name, description = path.stem, ""
    with open(path, encoding="utf-8", errors="replace") as f:
        first = f.readline()
    if first.startswith(HEADER_PREFIX):
        try:
            meta = json.loads(first[len(HEADER_PREFIX):])
            description = str(meta.get("description", ""))
        except (ValueError, AttributeError):
            pass
    counter = RejectCounter()
    frames = tuple(read_ndjson(path, counter))
    if not frames:
        raise ParamError("motions", f"{path}: no valid skel/1 frame")
    return Motion(name, description or f"frames from {path.name}", frames, None, counter.total)


def load_motions(directory) -> list[Motion]:
    """Every ``*.ndjson`` file of ``directory``, sorted by name."""
    d = Path(directory)
    if not d.is_dir():
        raise ParamError("motions", f"{d}: not a directory (expected a folder of NAME.ndjson skel/1 files)")
    files = sorted(d.glob("*.ndjson"))
    if not files:
        raise ParamError("motions", f"{d}: no *.ndjson file")
    return [load_motion(p) for p in files]


# ------------------------------------------------------------------------------ geometry helpers
@lru_cache(maxsize=1)
def _triangle():
    from app.control.trajectory import triangle

    return triangle(HOME_TOOL_M, size_m=0.2, edge_time_s=1.5)


def nominal_tool_point(t_s: float) -> np.ndarray:
    """The Exp-1 reference tool point at time t (the engine's triangle around the home tool
    point, 0.2 m, 1.5 s per edge, starting at t = 0): the path the arm would follow alone."""
    return np.array(_triangle().at(float(t_s)).x_m, dtype=float)


def _rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pitch_fwd(v, theta):
    """Rotate body-frame vectors so that +z tips toward +x by theta (a forward lean)."""
    c, s = math.cos(theta), math.sin(theta)
    out = np.array(v, dtype=float, copy=True)
    x, z = v[..., 0], v[..., 2]
    out[..., 0] = c * x + s * z
    out[..., 2] = -s * x + c * z
    return out


def _facing(pos, target) -> float:
    d = np.asarray(target, float)[:2] - np.asarray(pos, float)[:2]
    return math.atan2(d[1], d[0])


def _two_link(root, target, l1, l2, pole):
    """Elbow/knee of a two-link chain from ``root`` toward ``target``, bending toward ``pole``;
    returns (middle joint, end point) with the end clamped to the chain's reach."""
    root = np.asarray(root, float)
    dv = np.asarray(target, float) - root
    d = float(np.linalg.norm(dv))
    u = dv / d if d > 1e-9 else np.array([0.0, 0.0, -1.0])
    d = min(max(d, abs(l1 - l2) + 1e-3), (l1 + l2) * (1.0 - 1e-4))
    pole = np.asarray(pole, float)
    w = pole - np.dot(pole, u) * u
    nw = float(np.linalg.norm(w))
    if nw < 1e-6:
        w = np.cross(u, [0.0, 1.0, 0.0] if abs(u[1]) < 0.9 else [1.0, 0.0, 0.0])
        nw = float(np.linalg.norm(w))
    w = w / nw
    ca = (l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d)
    sa = math.sqrt(max(0.0, 1.0 - ca * ca))
    return root + l1 * (ca * u + sa * w), root + d * u


def _set_arm(J, side, target, yaw):
    """Right/Left arm of world joints ``J`` reaching ``target`` (None: hanging straight down)."""
    sh = J[_I["Shoulder" + side]]
    R = _rz(yaw)
    outward = R @ np.array([0.0, 1.0 if side == "Left" else -1.0, 0.0])
    back = R @ np.array([-1.0, 0.0, 0.0])
    tgt = sh + np.array([0.02, 0.0, -(_L_UPPER + _L_FORE + _L_HAND) * 0.98]) if target is None else target
    l2 = _L_FORE + _L_HAND
    elbow, hand = _two_link(sh, tgt, _L_UPPER, l2, 0.6 * back + 0.4 * outward + np.array([0.0, 0.0, -0.7]))
    J[_I["Elbow" + side]] = elbow
    J[_I["Wrist" + side]] = elbow + (hand - elbow) * (_L_FORE / l2)
    J[_I["Hand" + side]] = hand


def posture(position_m, yaw_rad, *, lean_rad=0.0, crouch_m=0.0, hands=None) -> np.ndarray:
    """(20, 3) world joints of a person at floor point ``position_m`` facing ``yaw_rad`` with the
    torso leaning forward ``lean_rad`` about the hips, the hips lowered ``crouch_m`` (knees bend
    forward, hips move back a quarter of it, feet stay) and the hands at ``hands = {"Right":
    world point or None (hanging), "Left": ...}`` (arms not listed hang down)."""
    J = np.array(_TEMPLATE, dtype=float, copy=True)
    c = float(crouch_m)
    shift = np.array([-0.25 * c, 0.0, -c])
    if c > 0.0:
        hip_idx = [k for k, n in enumerate(KINECT_V1_JOINTS) if not n.startswith(("Knee", "Ankle", "Foot"))]
        J[hip_idx] += shift
        for side in ("Left", "Right"):
            hip, knee, ankle = (_I[n + side] for n in ("Hip", "Knee", "Ankle"))
            l1 = float(np.linalg.norm(_TEMPLATE[knee] - _TEMPLATE[hip]))
            l2 = float(np.linalg.norm(_TEMPLATE[ankle] - _TEMPLATE[knee]))
            knee_p, _ = _two_link(J[ankle], J[hip], l2, l1, np.array([1.0, 0.0, 0.0]))
            J[knee] = knee_p
    if lean_rad:
        hipc = J[_I["HipCenter"]].copy()
        idx = list(_UPPER)
        J[idx] = _pitch_fwd(J[idx] - hipc, float(lean_rad)) + hipc
    W = J @ _rz(yaw_rad).T + np.asarray(position_m, float)
    for side in ("Left", "Right"):
        _set_arm(W, side, None if not hands or hands.get(side) is None else np.asarray(hands[side], float), yaw_rad)
    return W


class _Walk:
    """Straight walk from p0 to p1 starting at t0 with a trapezoidal speed profile (ramps ta)."""

    def __init__(self, p0, p1, speed, t0=0.0, ta=0.5, stride=1.4):
        self.p0, self.p1 = np.asarray(p0, float), np.asarray(p1, float)
        self.D = float(np.linalg.norm(self.p1 - self.p0))
        self.u = (self.p1 - self.p0) / self.D if self.D > 0 else np.zeros(3)
        self.v, self.t0, self.stride = float(speed), float(t0), float(stride)
        self.ta = min(float(ta), self.D / self.v)
        self.T = self.D / self.v + self.ta

    @property
    def t_end(self):
        return self.t0 + self.T

    def at(self, t):
        tau, v, ta, T = t - self.t0, self.v, self.ta, self.T
        a = v / ta
        if tau <= 0:
            s, sp = 0.0, 0.0
        elif tau < ta:
            s, sp = 0.5 * a * tau * tau, a * tau
        elif tau < T - ta:
            s, sp = 0.5 * v * ta + v * (tau - ta), v
        elif tau < T:
            r = T - tau
            s, sp = self.D - 0.5 * a * r * r, a * r
        else:
            s, sp = self.D, 0.0
        return self.p0 + s * self.u, sp, s

    def pose(self, t, yaw=None, reach=None, amp_scale=1.0):
        p, sp, s = self.at(t)
        yaw = math.atan2(self.u[1], self.u[0]) if yaw is None else yaw
        return person_pose(p, yaw, 2.0 * math.pi * s / self.stride, amp_scale * min(sp / 1.2, 1.0), reach=reach)


def _pulses(t, start, out_s, hold_s, back_s, rest_s, count):
    """Blend 0..1 of ``count`` reach/withdraw cycles (min-jerk out, hold, min-jerk back, rest)."""
    tau = t - start
    if tau < 0:
        return 0.0
    period = out_s + hold_s + back_s + rest_s
    n = math.floor(tau / period)
    if n >= count:
        return 0.0
    tc = tau - n * period
    if tc < out_s:
        return min_jerk(tc / out_s)
    tc -= out_s
    if tc < hold_s:
        return 1.0
    tc -= hold_s
    if tc < back_s:
        return 1.0 - min_jerk(tc / back_s)
    return 0.0


def _frames(duration_s, bodies_at, sensor=None):
    """Frames at 30 Hz for t in [0, duration]: ``bodies_at(t) -> [(id, joints)]``; ``sensor(k, t,
    bodies) -> list[Body] | None`` (None: frame dropped) models sensor effects."""
    out = []
    n = int(round(duration_s * RATE_HZ))
    for k in range(n + 1):
        t = round(k / RATE_HZ, 6)
        people = [(bid, np.round(np.asarray(j, float), ROUND_DECIMALS)) for bid, j in bodies_at(t)]
        if sensor is None:
            bodies = [Body(bid, j, np.full(j.shape[0], TRACKED, dtype=np.int8)) for bid, j in people]
        else:
            bodies = sensor(k, t, people)
            if bodies is None:
                continue
        for b in bodies:
            b.joints.flags.writeable = False
            b.state.flags.writeable = False
        out.append(SkeletonFrame(t_s=t, sensor=SENSOR, units="m", frame="robot", bodies=tuple(bodies)))
    return tuple(out)


def _reach_time(distance_m, peak_speed_m_s):
    """Duration of a min-jerk move of ``distance_m`` whose peak speed is ``peak_speed_m_s``."""
    return 1.875 * distance_m / peak_speed_m_s


# ------------------------------------------------------------------------------ the motions
def walk_in_stop() -> Motion:
    w = _Walk((2.6, 0.35, 0.0), (0.92, 0.05, 0.0), 1.2, t0=0.5)
    yaw_end = _facing((0.92, 0.05), (0.0, 0.0))

    def bodies(t):
        p, sp, s = w.at(t)
        yaw = math.atan2(w.u[1], w.u[0])
        if t > w.t_end:  # turn to face the arm squarely
            yaw = yaw + (yaw_end - yaw) * min_jerk((t - w.t_end) / 0.6)
        return [(1, person_pose(p, yaw, 2 * math.pi * s / 1.4, min(sp / 1.2, 1.0)))]

    return Motion("walk_in_stop", "walks in from 2.6 m at 1.2 m/s and stops with the torso ~0.18 m in front of the tool",
                  _frames(10.0, bodies))


def _jab(name, description, pos, side, target, peak_m_s, start=1.0, hold=0.4, rest=1.2, count=3, duration=10.0):
    pos = np.asarray(pos, float)
    yaw = _facing(pos, target)
    rest_pose = person_pose(pos, yaw)
    dist = float(np.linalg.norm(np.asarray(target) - rest_pose[_I["Hand" + side]]))
    out_s = _reach_time(dist, peak_m_s)
    back_s = _reach_time(dist, min(peak_m_s, 1.0))

    def bodies(t):
        b = _pulses(t, start, out_s, hold, back_s, rest, count)
        return [(1, person_pose(pos, yaw, reach={side: (np.asarray(target, float), b)}))]

    return Motion(name, description, _frames(duration, bodies))


def jab_1ms() -> Motion:
    return _jab("jab_1ms", "standing in front, jabs the right hand at the home tool point three times (peak 1 m/s)",
                (1.00, -0.22, 0.0), "Right", HOME_TOOL_M, 1.0)


def jab_2ms() -> Motion:
    mid_forearm = 0.5 * (HOME_ELBOW_M + HOME_WRIST_M)
    return _jab("jab_2ms", "standing front-left, jabs the left hand at the middle of the home forearm three times (peak 2 m/s)",
                (0.90, 0.32, 0.0), "Left", mid_forearm, 2.0)


def limb_in_path() -> Motion:
    tri = _triangle()
    corner = np.array(tri.vertices_m[2], dtype=float)  # lower corner on the -y side
    pos = np.array([0.72, -0.58, 0.0])
    yaw = _facing(pos, corner)

    def bodies(t):
        s = min_jerk((t - 1.5) / 1.5) - min_jerk((t - 8.0) / 1.5)
        return [(1, person_pose(pos, yaw, reach={"Right": (corner, s)}))]

    return Motion("limb_in_path", "from the front-right, rests the right hand on the triangle's lower-right corner "
                  "(in the task path) from 3 s to 8 s", _frames(10.0, bodies))


def lean_over() -> Motion:
    pos = np.array([1.05, 0.10, 0.0])
    yaw = _facing(pos, (0.0, 0.0))
    table = {"Right": np.array([0.50, 0.40, 0.82]), "Left": np.array([0.50, -0.22, 0.82])}
    rest = person_pose(pos, yaw)

    def bodies(t):
        s = min_jerk((t - 1.5) / 2.0) - min_jerk((t - 7.5) / 2.0)
        hands = {side: (1 - s) * rest[_I["Hand" + side]] + s * table[side] for side in ("Right", "Left")}
        return [(1, posture(pos, yaw, lean_rad=1.0 * s, hands=hands))]

    return Motion("lean_over", "stands 1.05 m in front and leans 1.0 rad forward over the arm (head above the wrist), "
                  "hands on a table either side of it, for 4 s", _frames(10.0, bodies))


def two_people() -> Motion:
    w1 = _Walk((2.0, 1.3, 0.0), (0.80, 0.48, 0.0), 1.1, t0=0.3)
    w2 = _Walk((2.1, -1.4, 0.0), (0.78, -0.42, 0.0), 1.1, t0=1.0)
    tgt1 = HOME_ELBOW_M + np.array([0.0, 0.16, 0.04])
    tgt2 = HOME_TOOL_M + np.array([0.02, -0.15, 0.0])

    def bodies(t):
        b1 = _pulses(t, w1.t_end + 0.5, 0.8, 1.5, 0.8, 0.8, 2)
        b2 = _pulses(t, w2.t_end + 0.3, 0.8, 1.5, 0.8, 0.8, 2)
        p1, _, _ = w1.at(t)
        p2, _, _ = w2.at(t)
        y1 = math.atan2(w1.u[1], w1.u[0]) if t < w1.t_end else _facing(p1, tgt1)
        y2 = math.atan2(w2.u[1], w2.u[0]) if t < w2.t_end else _facing(p2, tgt2)
        return [(1, w1.pose(t, y1, reach={"Right": (tgt1, b1)})), (2, w2.pose(t, y2, reach={"Left": (tgt2, b2)}))]

    return Motion("two_people", "two people walk in from front-left and front-right and reach for the elbow and the tool "
                  "from both sides, twice", _frames(11.0, bodies))


def creep_to_base() -> Motion:
    p0 = np.array([1.50, -0.35, 0.0])
    u = p0 / np.linalg.norm(p0)
    w = _Walk(p0, 0.27 * u, 0.12, t0=0.3, ta=0.5, stride=0.5)
    yaw = _facing(p0, (0.0, 0.0))

    def bodies(t):
        p, sp, s = w.at(t)
        return [(1, person_pose(p, yaw, 2 * math.pi * s / 0.5, 0.25 if sp > 0 else 0.0))]

    return Motion("creep_to_base", "creeps at 0.12 m/s straight at the pedestal until the torso axis is 0.27 m from it",
                  _frames(12.0, bodies))


def hand_follows_tool() -> Motion:
    pos = np.array([0.98, -0.42, 0.0])
    yaw = _facing(pos, HOME_TOOL_M)
    side = np.array([0.25, -1.0, 0.0])
    side /= np.linalg.norm(side)

    def bodies(t):
        close = min_jerk((t - 1.5) / 3.0)
        away = min_jerk((t - 8.5) / 1.2)
        off = (0.40 - 0.24 * close + 0.4 * away) * side
        target = nominal_tool_point(max(t - 0.15, 0.0)) + off  # lags the recorded path by 0.15 s
        b = min_jerk(t / 1.0)
        return [(1, person_pose(pos, yaw, reach={"Right": (target, b)}))]

    return Motion("hand_follows_tool", "the right hand follows the recorded nominal tool path (triangle), 0.40 m off "
                  "closing to 0.16 m, then withdraws", _frames(10.0, bodies))


def noisy_sensor() -> Motion:
    pos = np.array([1.00, -0.30, 0.0])
    target = np.array([0.45, -0.17, 1.00])
    yaw = _facing(pos, target)

    def bodies(t):
        b = _pulses(t, 0.8, 1.0, 1.5, 1.0, 0.8, 3)
        return [(1, person_pose(pos, yaw, reach={"Right": (target, b)}))]

    arm_r = [_I[n] for n in ("ElbowRight", "WristRight", "HandRight")]

    def sensor(k, t, people):
        rng = np.random.default_rng(np.random.SeedSequence([8008, k]))
        if 4.0 <= t < 4.8:  # blackout: the sensor sends nothing
            return None
        if k > 0 and rng.random() < 0.08:  # a dropped frame (never the first: stamps start at 0)
            return None
        bodies = []
        for bid, j in people:
            j = j + rng.normal(0.0, 0.015, size=j.shape)
            state = np.full(j.shape[0], TRACKED, dtype=np.int8)
            if rng.random() < 0.3:
                m = int(rng.integers(1, 5))
                which = rng.choice(j.shape[0], size=m, replace=False)
                state[which] = INFERRED
                j[which] += rng.normal(0.0, 0.05, size=(m, 3))
            if rng.random() < 0.1:
                state[arm_r[int(rng.integers(0, 3))]] = NOT_TRACKED
            bodies.append(Body(bid, np.round(j, ROUND_DECIMALS), state))
        return bodies

    return Motion("noisy_sensor", "a person reaching toward the forearm seen by a bad sensor: 1.5 cm jitter, 8 % dropped "
                  "frames, inferred joints, a lost forearm now and then, a 0.8 s blackout at 4 s",
                  _frames(10.0, bodies, sensor), truth=_frames(10.0, bodies))


def appear_inside() -> Motion:
    pos = np.array([0.74, -0.40, 0.0])
    fore = 0.5 * (HOME_ELBOW_M + HOME_WRIST_M) + np.array([0.03, 0.0, 0.0])
    yaw = _facing(pos, fore)
    start = fore + np.array([0.0, -0.245, 0.0])  # hand centre 0.245 m: surface gap ~0.15 m
    end = fore + np.array([0.0, -0.125, 0.0])

    def bodies(t):
        if t < 2.5:
            return []
        s = min_jerk((t - 3.0) / (0.12 * 1.875 / 0.3)) - min_jerk((t - 7.0) / 1.0)
        back = min_jerk((t - 8.0) / 1.0)
        target = (1 - s) * start + s * end
        return [(7, person_pose(pos, yaw, reach={"Right": (target, 1.0 - back)}))]

    return Motion("appear_inside", "nobody for 2.5 s, then a person is tracked at once with the right hand ~0.15 m from "
                  "the home forearm (inside the buffer) and pushes it 0.12 m closer", _frames(10.0, bodies))


def fast_walkby() -> Motion:
    w1 = _Walk((0.90, -3.0, 0.0), (0.90, 3.0, 0.0), 2.0, t0=0.5, ta=0.6, stride=1.8)
    w2 = _Walk((0.90, 3.0, 0.0), (0.90, -3.0, 0.0), 2.0, t0=w1.t_end + 1.5, ta=0.6, stride=1.8)

    y1, y2 = math.atan2(w1.u[1], w1.u[0]), math.atan2(w1.u[1], w1.u[0]) + math.pi

    def bodies(t):
        if t <= w1.t_end:
            return [(1, w1.pose(t))]
        if t < w2.t0:  # turning round on the spot at the far end
            p, _, s = w1.at(t)
            yaw = y1 + (y2 - y1) * min_jerk((t - w1.t_end) / (w2.t0 - w1.t_end))
            return [(1, person_pose(p, yaw, 2 * math.pi * s / w1.stride, 0.0))]
        return [(1, w2.pose(t, yaw=y2))]

    return Motion("fast_walkby", "jogs past at 2 m/s along x = 0.90 m (the near arm swings a few cm from the tool at home), and back",
                  _frames(10.0, bodies))


def crouch_pedestal() -> Motion:
    w = _Walk((1.2, -0.85, 0.0), (0.40, -0.26, 0.0), 0.9, t0=0.5)
    yaw_end = _facing((0.40, -0.26), (0.0, 0.0))
    floor = {"Right": np.array([0.16, -0.02, 0.10]), "Left": np.array([0.22, -0.22, 0.06])}

    def bodies(t):
        p, sp, s = w.at(t)
        walk_yaw = math.atan2(w.u[1], w.u[0])
        if t <= w.t_end:
            return [(1, person_pose(p, walk_yaw, 2 * math.pi * s / 1.4, min(sp / 1.2, 1.0)))]
        c = min_jerk((t - w.t_end - 0.3) / 1.5) - min_jerk((t - 8.5) / 1.2)
        yaw = walk_yaw + (yaw_end - walk_yaw) * min_jerk((t - w.t_end) / 0.5)
        rest = person_pose(p, yaw)
        hands = {sd: (1 - c) * rest[_I["Hand" + sd]] + c * floor[sd] for sd in ("Right", "Left")}
        return [(1, posture(p, yaw, lean_rad=0.55 * c, crouch_m=0.45 * c, hands=hands))]

    return Motion("crouch_pedestal", "walks to the front-right of the pedestal and crouches beside it (hips down 0.45 m), "
                  "reaching for the floor next to it", _frames(11.0, bodies))


def stand_far() -> Motion:
    pos = np.array([1.50, 0.0, 0.0])
    yaw = math.pi

    def bodies(t):
        wave = 0.5 + 0.5 * math.sin(2 * math.pi * 0.8 * t)
        target = pos + np.array([-0.05, 0.35 + 0.15 * wave, 1.55 + 0.1 * wave])  # right hand up (+y is its right)
        return [(1, person_pose(pos, yaw, reach={"Right": (target, min_jerk((t - 1.0) / 1.0))}))]

    return Motion("stand_far", "control case: stands 1.5 m in front of the arm and waves", _frames(8.0, bodies))


MOTIONS = {
    "walk_in_stop": walk_in_stop,
    "jab_1ms": jab_1ms,
    "jab_2ms": jab_2ms,
    "limb_in_path": limb_in_path,
    "lean_over": lean_over,
    "two_people": two_people,
    "creep_to_base": creep_to_base,
    "hand_follows_tool": hand_follows_tool,
    "noisy_sensor": noisy_sensor,
    "appear_inside": appear_inside,
    "fast_walkby": fast_walkby,
    "crouch_pedestal": crouch_pedestal,
    "stand_far": stand_far,
}


def builtin_motion(name: str) -> Motion:
    fn = MOTIONS.get(name)
    if fn is None:
        raise ParamError("motion", f"unknown motion {name!r}; choose one of {', '.join(MOTIONS)}")
    return fn()


def builtin_motions() -> list[Motion]:
    return [fn() for fn in MOTIONS.values()]


__all__ = ["Motion", "MOTIONS", "builtin_motion", "builtin_motions", "export_motions", "load_motion",
           "load_motions", "nominal_tool_point", "posture"]
