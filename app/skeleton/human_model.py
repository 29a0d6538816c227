"""From validated ``skel/1`` frames to the controller's obstacles: one capsule per bone of
every tracked person, in the robot frame, with filtered end-point velocities and accelerations.

Per frame (:meth:`HumanModel.update`, called by a source thread):

1. units -> metres (``mm`` x 1e-3);
2. ``frame == "camera"``: ``p_robot = R p_camera + t`` with the 4x4 ``T_robot_camera``
   (robot <- camera, see :mod:`app.skeleton.calibration`); ``"robot"``: as is. A camera-frame
   frame with no extrinsics configured is refused (``FrameError("frame")``) -- guessing the
   identity would put people in the wrong place;
3. the per-joint alpha-beta-gamma tracker (:mod:`app.skeleton.filter`), on the sender's
   timestamps ``frame.t_s``, in the robot frame (so velocities are robot-frame too);
4. per bone of the sensor's map (:data:`app.skeleton.joints.SENSOR_MAPS`): dropped if either
   end is not tracked (state 0); radius = the limb class's radius, plus
   ``inferred_margin_m`` if either end is only inferred (state 1); label
   ``"body<id>:<joint a>-<joint b>"``.

The bodies in a frame are the complete current set: a body absent from a frame has no
capsules (its filter state is kept for ``reset_after_s`` in case it comes back).

Publishing: :meth:`obstacles` (the control loop) returns the latest :class:`ObstacleCapsules`
by reading one attribute -- the writer builds a complete new snapshot and swaps the reference
(atomic in CPython), so the reader never takes a lock and never sees half an update. The
snapshot is a new object only when its content changes (an identical frame, or a second empty
frame, keeps the old object, so ``is`` tells the loop whether to rebuild pair tables). Its
arrays are fresh, C-contiguous float64 and never written after publication; they are not
flagged read-only (numba would compile a second specialisation for read-only arrays), so
callers must not write into them.

Staleness: :meth:`obstacles` does not age out -- the last known people stay where they were
seen. The caller must check :meth:`is_stale` / :meth:`status` (``stale`` is True before the
first frame and when no frame arrived for more than ``stale_after_s`` on the receiver's clock)
and act (e.g. safe hold).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from app.errors import ParamError
from app.geometry.capsules import ObstacleCapsules
from app.skeleton.calibration import check_rigid
from app.skeleton.filter import FilterParams, SkeletonFilter
from app.skeleton.format import FrameError
from app.skeleton.frame import INFERRED, NOT_TRACKED, UNIT_SCALE_TO_M, SkeletonFrame
from app.skeleton.joints import DEFAULT_RADII_M, SENSOR_MAPS

MAX_RADIUS_M = 1.0
MAX_MARGIN_M = 0.5


@dataclass(frozen=True)
class _Status:
    received_s: float | None = None
    t_s: float | None = None
    sensor: str | None = None
    bodies: tuple[int, ...] = ()
    capsules: int = 0
    frames: int = 0
    dropped_bones: int = 0


def _number(field: str, v, lo: float, hi: float, unit: str) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not lo <= v <= hi:
        raise ParamError(field, f"must be a finite number in [{lo:g}, {hi:g}] {unit}, got {v!r}")
    return float(v)


class HumanModel:
    """Tracked people -> obstacle capsules in the robot frame. One writer (``update``), any
    number of lock-free readers (``obstacles``, ``status``)."""

    def __init__(
        self,
        T_robot_camera=None,
        radii_m: dict[str, float] | None = None,
        inferred_margin_m: float = 0.05,
        stale_after_s: float = 0.2,
        tau_s: float = 0.1,
        reset_after_s: float = 0.5,
        filter_order: int = 3,
        two_point_init: bool = True,
    ):
        """``T_robot_camera``: 4x4 robot <- camera rigid transform (``p_robot = T p_camera``),
        or None to accept only robot-frame frames. ``radii_m``: overrides of
        :data:`DEFAULT_RADII_M` per limb class [m]. ``inferred_margin_m``: added to the radius
        of a bone with an inferred end [m]. ``stale_after_s``: status turns stale after this
        long without a frame [s]. ``tau_s``, ``reset_after_s``, ``filter_order``,
        ``two_point_init``: see :class:`app.skeleton.filter.FilterParams`."""
        self._T = None if T_robot_camera is None else check_rigid(T_robot_camera, "T_robot_camera")
        if radii_m is not None and not isinstance(radii_m, dict):
            raise ParamError("radii_m", f"must be a dict limb class -> radius [m], got {type(radii_m).__name__}")
        radii = dict(DEFAULT_RADII_M)
        for k, v in (radii_m or {}).items():
            if k not in DEFAULT_RADII_M:
                raise ParamError(f"radii_m[{k!r}]", f"unknown limb class; valid: {', '.join(DEFAULT_RADII_M)}")
            radii[k] = _number(f"radii_m[{k!r}]", v, 0.0, MAX_RADIUS_M, "m")
        self.radii_m = radii
        self.inferred_margin_m = _number("inferred_margin_m", inferred_margin_m, 0.0, MAX_MARGIN_M, "m")
        self.stale_after_s = _number("stale_after_s", stale_after_s, 1e-3, 60.0, "s")
        self.filter_params = FilterParams(tau_s=tau_s, reset_after_s=reset_after_s, order=filter_order, two_point_init=two_point_init)
        self._filter = SkeletonFilter(self.filter_params)
        self._bone_radius = {s: np.array([radii[c] for c in m.limbs]) for s, m in SENSOR_MAPS.items()}
        self._bone_labels = {s: tuple(f"{a}-{b}" for a, b in m.bone_names()) for s, m in SENSOR_MAPS.items()}
        self._bone_idx = {s: (np.array([a for a, _ in m.bones]), np.array([b for _, b in m.bones])) for s, m in SENSOR_MAPS.items()}
        self._write_lock = threading.Lock()
        self._snapshot = ObstacleCapsules.empty()
        self._status = _Status()

    # ------------------------------------------------------------------------ writer side
    def update(self, frame: SkeletonFrame, received_s: float) -> ObstacleCapsules:
        """Fold in one validated frame (``received_s``: the receiver's clock when it arrived
        [s]) and publish the new obstacles, which are also returned. Raises
        :class:`FrameError` ("frame") for a camera-frame frame without extrinsics."""
        if not isinstance(frame, SkeletonFrame):
            raise TypeError(f"update() needs a SkeletonFrame (from app.skeleton.format.parse_frame), got {type(frame).__name__}")
        if not isinstance(received_s, (int, float)) or isinstance(received_s, bool) or not math.isfinite(received_s):
            raise ParamError("received_s", f"must be a finite number [s], got {received_s!r}")
        if frame.frame == "camera" and self._T is None:
            raise FrameError(
                "frame",
                "frame is 'camera' but this HumanModel has no T_robot_camera extrinsics "
                "(run `riskspace calibrate`, or send frame 'robot')",
                "frame",
            )
        with self._write_lock:
            snap, ids, dropped = self._build(frame)
            self._filter.prune(frame.t_s, keep=ids)
            old = self._snapshot
            if not _same(old, snap):
                self._snapshot = snap  # the atomic publish
            prev = self._status
            self._status = _Status(
                received_s=float(received_s),
                t_s=frame.t_s,
                sensor=frame.sensor,
                bodies=ids,
                capsules=self._snapshot.count,
                frames=prev.frames + 1,
                dropped_bones=dropped,
            )
            return self._snapshot

    def _build(self, frame: SkeletonFrame):
        scale = UNIT_SCALE_TO_M[frame.units]
        ia, ib = self._bone_idx[frame.sensor]
        radius0 = self._bone_radius[frame.sensor]
        names = self._bone_labels[frame.sensor]
        parts = []
        labels: list[str] = []
        ids = []
        dropped = 0
        for body in frame.bodies:
            p = np.asarray(body.joints, dtype=float) * scale
            if frame.frame == "camera":
                p = p @ self._T[:3, :3].T + self._T[:3, 3]
            state = np.asarray(body.state)
            x, v, a = self._filter.update(body.id, frame.t_s, p, state != NOT_TRACKED)
            ids.append(body.id)
            sa, sb = state[ia], state[ib]
            keep = (sa != NOT_TRACKED) & (sb != NOT_TRACKED)
            dropped += int(np.count_nonzero(~keep))
            if not keep.any():
                continue
            ka, kb = ia[keep], ib[keep]
            inferred = (sa[keep] == INFERRED) | (sb[keep] == INFERRED)
            r = radius0[keep] + np.where(inferred, self.inferred_margin_m, 0.0)
            parts.append((x[ka], x[kb], r, v[ka], v[kb], a[ka], a[kb]))
            prefix = f"body{body.id}:"
            labels.extend(prefix + names[k] for k in np.flatnonzero(keep))
        if not parts:
            return ObstacleCapsules.empty(), tuple(ids), dropped
        cols = [np.ascontiguousarray(np.concatenate([pt[i] for pt in parts])) for i in range(7)]
        snap = ObstacleCapsules(*cols, labels=tuple(labels))
        snap.check_finite()
        return snap, tuple(ids), dropped

    def reset(self) -> None:
        """Forget every body and publish no obstacles (status back to "no frame yet")."""
        with self._write_lock:
            self._filter.reset()
            self._snapshot = ObstacleCapsules.empty()
            self._status = _Status()

    # ------------------------------------------------------------------------ reader side
    def obstacles(self) -> ObstacleCapsules:
        """The latest snapshot (lock-free; do not write into its arrays)."""
        return self._snapshot

    def is_stale(self, now_s: float) -> bool:
        st = self._status
        return st.received_s is None or now_s - st.received_s > self.stale_after_s

    def status(self, now_s: float) -> dict:
        """``frame_age_s`` (None before the first frame; clamped at 0), ``stale``, ``bodies``
        (ids in the last frame), ``capsules``, ``last_sensor``, plus ``frames`` (accepted so
        far), ``last_t_s`` (sender time of the last frame), ``dropped_bones`` (bones with an
        untracked end in the last frame). ``now_s`` on the same clock as ``received_s``."""
        st = self._status
        age = None if st.received_s is None else max(0.0, float(now_s) - st.received_s)
        return {
            "frame_age_s": age,
            "stale": age is None or age > self.stale_after_s,
            "bodies": list(st.bodies),
            "capsules": st.capsules,
            "last_sensor": st.sensor,
            "frames": st.frames,
            "last_t_s": st.t_s,
            "dropped_bones": st.dropped_bones,
        }


def _same(a: ObstacleCapsules, b: ObstacleCapsules) -> bool:
    if a.labels != b.labels or a.count != b.count:
        return False
    return all(
        np.array_equal(x, y)
        for x, y in (
            (a.a_m, b.a_m), (a.b_m, b.b_m), (a.radius_m, b.radius_m), (a.va_m_s, b.va_m_s),
            (a.vb_m_s, b.vb_m_s), (a.aa_m_s2, b.aa_m_s2), (a.ab_m_s2, b.ab_m_s2),
        )
    )
