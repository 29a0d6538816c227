"""Is a human motion *physically avoidable* by the arm? Computed from geometry and the arm's
limits only -- never from what a controller did (DESIGN §8: "claims about safety are numbers
from a battery of human motions, per controller, with the physically unavoidable cases named
as such").

The margin is ``m = 0.5 d̄_C`` (0.125 m with the default d̄_C = 0.25 m): a motion is avoidable
when *some* arm trajectory within the joint limits keeps every robot capsule at least ``m``
from every bone capsule of every person, at every frame. Two criteria, checked in order:

(a) **Fixed geometry.** Capsules that no joint can move -- found numerically: those whose world
    end points are the same in every pose (the pedestal ``base_link#0`` and the shoulder sphere
    ``link1#0``, which sits on joint 1's axis). If any bone capsule comes within ``m`` of one of
    them, the motion is **unavoidable** (reason: which bone, which robot capsule, when, how
    close).

(b) **Reachability** (a dynamic program in time over a sampled configuration set):

    * *Reaction onset.* The arm follows its nominal task (the engine's triangle, by position IK
      warm-started from the home pose, or the home pose for ``hold``) until the first frame in
      which a person comes within d̄_C of it at its nominal pose -- no controller can act on a
      person outside its buffer, and the DP must not use foresight before that. The arm's
      pose at that moment, ``q_on``, starts the search.
    * *Configurations.* A grid over shoulder yaw, shoulder pitch and elbow centred on ``q_on``
      (the other three joints stay at ``q_on``'s values: a subset of what the arm can do, so
      this side of the approximation is conservative), spacing ``h_i = q̇_max,i Δt`` with
      ``Δt = 0.1 s`` (0.30 / 0.30 / 0.35 rad), inside the joint limits less d̄_J (the
      controllers keep that buffer too). Poses in self collision (the SRDF's pairs) or under
      the floor are excluded.
    * *Transitions.* In one step Δt every joint moves at most one grid cell (``|Δq_i| <=
      q̇_max,i Δt``: the speed limit). The acceleration limit makes a real arm starting from
      rest lag a full-speed cell path by ``τ = max_i q̇_max,i / (2 q̈_max,i)`` (25 ms); so a
      configuration's clearance at step k is its *minimum over every frame in
      [t_k - Δt/2, t_k + Δt/2 + τ]* (the frame held at the start of the window included: the
      person stays where last seen until the next frame). Moves between cells are not swept,
      and lags longer than τ (a full reversal at speed takes 2 q̇_max / q̈_max = 0.1 s) are
      not modelled: this side is optimistic at the grid's resolution.
    * *Value.* The bottleneck DP ``V_{k+1}(j) = min(c_{k+1}(j), max_{i ~ j} V_k(i))`` gives the
      best worst-case clearance any such trajectory keeps; with ``V_0 = c_0(q_on)``. If its
      maximum falls below ``m`` at some step, the motion is **unavoidable** from then (reason:
      when, which bone is closest to the best remaining configuration, how close). At step 0
      that means the person came within ``m`` of the arm within Δt/2 + τ (75 ms) of entering
      its buffer, before the arm could move one cell: no time to react.

Otherwise the motion is **avoidable**, and ``best_clearance_m`` says by how much (capped at
``CAP_M``; a motion that never enters the buffer reports its smallest nominal clearance).

Approximation, stated plainly: the configuration set is a coarse 3-D subset (conservative),
time and cells are sampled (slightly optimistic between samples); the verdict is a physical
plausibility check at ~0.3 rad / 0.1 s resolution, not a proof. Deterministic: fixed grids,
numpy/numba arithmetic with no randomness; ~1 s per motion on one core.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from app.errors import ConfigError
from app.geometry._kernels import segment_distances_numba
from app.sim._kernels import min_distance_kernel
from app.skeleton.frame import NOT_TRACKED
from app.skeleton.joints import DEFAULT_RADII_M, SENSOR_MAPS

DT_S = 0.1  # DP step [s]
CAP_M = 0.5  # clearances above this are "far" (reported as CAP_M; the distance kernel skips such pairs)
GRID_JOINTS = (0, 1, 3)  # shoulder yaw, shoulder pitch, elbow


@lru_cache(maxsize=None)
def _bones(sensor: str):
    """(parent index, child index, radius, name) arrays of a sensor's bones (the human model's)."""
    m = SENSOR_MAPS[sensor]
    a = np.array([i for i, _ in m.bones])
    b = np.array([j for _, j in m.bones])
    r = np.array([DEFAULT_RADII_M[c] for c in m.limbs])
    names = tuple(f"{m.joints[i]}-{m.joints[j]}" for i, j in m.bones)
    return a, b, r, names


@dataclass(frozen=True)
class Avoidability:
    avoidable: bool
    criterion: str  # "fixed_geometry" | "reachability" | "" (avoidable)
    reason: str
    t_s: float | None  # when the criterion failed (None if avoidable)
    bone: str | None  # "body<id>:<joint a>-<joint b>"
    robot_capsule: str | None
    margin_m: float
    best_clearance_m: float  # best worst-case clearance achievable (movable links), capped at CAP_M
    fixed_clearance_m: float  # closest approach to fixed geometry, capped at CAP_M
    onset_s: float | None  # first frame within d̄_C of the nominal arm (None: never)

    def to_json(self) -> dict:
        d = asdict(self)
        for k in ("t_s", "margin_m", "best_clearance_m", "fixed_clearance_m", "onset_s"):
            if d[k] is not None:
                d[k] = round(float(d[k]), 4)
        return d


# ------------------------------------------------------------------------------ people
def _people(frame, T_robot_camera=None):
    """Bone capsules of every body of a frame: (a (B,3), b (B,3), r (B,), labels), robot frame,
    metres. Bones with a not-tracked end are dropped (as the human model does); camera-frame
    frames need ``T_robot_camera`` (4x4, robot <- camera)."""
    scale = 1e-3 if frame.units == "mm" else 1.0
    if frame.frame == "camera" and T_robot_camera is None:
        raise ConfigError("avoidability: a camera-frame motion needs the camera->robot extrinsics")
    ia, ib, br, names = _bones(frame.sensor)
    A, B, R, L = [], [], [], []
    for body in frame.bodies:
        j = np.asarray(body.joints, float) * scale
        if frame.frame == "camera":
            T = np.asarray(T_robot_camera, float)
            j = j @ T[:3, :3].T + T[:3, 3]
        st = np.asarray(body.state)
        keep = (st[ia] != NOT_TRACKED) & (st[ib] != NOT_TRACKED)
        A.append(j[ia[keep]])
        B.append(j[ib[keep]])
        R.append(br[keep])
        L.extend(f"body{body.id}:{names[i]}" for i in np.flatnonzero(keep))
    if not A:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), []
    return np.vstack(A), np.vstack(B), np.concatenate(R), L


def _pair_min(ca, cb, cr, pa, pb, pr):
    """(C, P) surface distances between C robot capsules and P person capsules."""
    C, P = ca.shape[0], pa.shape[0]
    res = segment_distances_numba(np.repeat(ca, P, axis=0), np.repeat(cb, P, axis=0), np.repeat(cr, P),
                                  np.tile(pa, (C, 1)), np.tile(pb, (C, 1)), np.tile(pr, C))
    return res.d_m.reshape(C, P)


# ------------------------------------------------------------------------------ the arm
class _Arm:
    def __init__(self, robot):
        self.robot = robot
        rng_free = np.array([[0.0, 0.6, 0.0, 1.2, 0.0, 0.3], [1.0, -0.5, 0.7, -1.0, 0.4, -0.8], [-2.0, 1.2, -1.5, 0.5, -1.0, 1.0]])
        ends = [self.capsules(q) for q in rng_free]
        a0, b0 = ends[0][0], ends[0][1]
        moved = np.zeros(a0.shape[0], dtype=bool)
        for a, b, _ in ends[1:]:
            moved |= (np.abs(a - a0).max(axis=1) > 1e-9) | (np.abs(b - b0).max(axis=1) > 1e-9)
        self.fixed = np.flatnonzero(~moved)
        self.movable = np.flatnonzero(moved)
        self.names = robot.capsules.names
        self.fixed_a, self.fixed_b = a0[self.fixed], b0[self.fixed]
        self.radius = np.asarray(robot.capsules.radius_m, float)

    def capsules(self, q):
        kin = self.robot.kinematics(np.asarray(q, float), np.zeros(self.robot.n))
        a, b = self.robot.capsules_world(kin)
        return a, b, self.robot.capsules.radius_m

    def ok(self, a, b) -> bool:
        """No self collision (the SRDF's pairs) and nothing under the floor."""
        r = self.radius
        if np.any(np.minimum(a[self.movable, 2], b[self.movable, 2]) - r[self.movable] < 0.0):
            return False
        sp = self.robot.capsules.self_pairs
        if len(sp):
            i, j = sp[:, 0], sp[:, 1]
            d = segment_distances_numba(a[i], b[i], r[i], a[j], b[j], r[j]).d_m
            if np.any(d <= 0.0):
                return False
        return True


@lru_cache(maxsize=4)
def _arm():
    from app.robot.model import RobotModel

    return _Arm(RobotModel())


@lru_cache(maxsize=1)
def _triangle_table():
    """Nominal poses over one loop of the triangle at 120 Hz, by marching position IK from the
    home pose (so the branch is always the same)."""
    from app.sim.motions import nominal_tool_point

    robot = _arm().robot
    q = robot.q_home_rad.copy()
    out = []
    for s in range(540):
        q = robot.position_ik(nominal_tool_point(s / 120.0), q)
        out.append(q.copy())
    return np.array(out)


def nominal_q(task: str, t_s: float) -> np.ndarray:
    """The arm's nominal pose at t: the home pose (``hold``) or the triangle's tool point by
    position IK warm-started from the home pose (``triangle``; periodic, 4.5 s)."""
    robot = _arm().robot
    if task != "triangle":
        return robot.q_home_rad.copy()
    from app.sim.motions import nominal_tool_point

    tab = _triangle_table()
    tm = math.fmod(float(t_s), 4.5)
    k = int(round(tm * 120.0)) % len(tab)
    if abs(tm * 120.0 - round(tm * 120.0)) < 1e-9:
        return tab[k].copy()
    return robot.position_ik(nominal_tool_point(tm), tab[k])


# ------------------------------------------------------------------------------ the analysis
def analyse(frames, *, dbar_C_m: float = 0.25, dbar_J_deg: float = 10.0, task: str = "triangle",
            T_robot_camera=None) -> Avoidability:
    """Avoidability of a motion (a sequence of ``SkeletonFrame`` in time order; use the
    noise-free ``Motion.reference_frames``). See the module docstring for the rule."""
    arm = _arm()
    robot = arm.robot
    margin = 0.5 * float(dbar_C_m)
    frames = [f for f in frames]
    times = np.array([f.t_s for f in frames], dtype=float)
    people = [_people(f, T_robot_camera) for f in frames]
    R = arm.radius

    # (a) fixed geometry
    fixed_best, fixed_at, first = math.inf, None, None
    for i, (pa, pb, pr, lab) in enumerate(people):
        if not len(pr):
            continue
        d = _pair_min(arm.fixed_a, arm.fixed_b, R[arm.fixed], pa, pb, pr)
        k = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[k] < fixed_best:
            fixed_best, fixed_at = float(d[k]), (i, int(k[0]), int(k[1]))
        if first is None and d[k] < margin:
            first = (i, int(k[0]), int(k[1]), float(d[k]))
    fixed_clear = min(fixed_best, CAP_M)
    if first is not None:
        i, c, p, d1 = first
        cap = arm.names[arm.fixed[c]]
        bone = people[i][3][p]
        j, c2, p2 = fixed_at
        return Avoidability(False, "fixed_geometry",
                            f"{bone} comes within {d1:.3f} m of {cap} (fixed: no joint moves it) at t = "
                            f"{times[i]:.2f} s, < 0.5 d̄_C = {margin:.3f} m; closest {fixed_best:.3f} m "
                            f"({people[j][3][p2]}, {arm.names[arm.fixed[c2]]}) at t = {times[j]:.2f} s",
                            float(times[i]), bone, cap, margin, fixed_clear, fixed_clear, None)

    # reaction onset: the first frame within d̄_C of the nominal arm
    mv = arm.movable
    onset, nominal_min = None, math.inf
    for i, (pa, pb, pr, lab) in enumerate(people):
        if not len(pr):
            continue
        a, b, _ = arm.capsules(nominal_q(task, times[i]))
        d = float(_pair_min(a[mv], b[mv], R[mv], pa, pb, pr).min())
        if d <= dbar_C_m:
            onset = i
            break
        nominal_min = min(nominal_min, d)
    if onset is None:
        best = min(nominal_min, CAP_M)
        return Avoidability(True, "", f"never within d̄_C = {dbar_C_m:.3f} m of the arm's nominal path "
                            f"(closest {best:.3f} m); fixed geometry >= {fixed_clear:.3f} m",
                            None, None, None, margin, best, fixed_clear, None)

    # (b) reachability DP from q_on
    q_on = nominal_q(task, times[onset])
    lo = robot.q_min_rad + math.radians(dbar_J_deg)
    hi = robot.q_max_rad - math.radians(dbar_J_deg)
    h = robot.v_max_rad_s * DT_S
    axes = []
    for j in GRID_JOINTS:
        kmin = math.ceil((lo[j] - q_on[j]) / h[j] - 1e-9)
        kmax = math.floor((hi[j] - q_on[j]) / h[j] + 1e-9)
        kmin, kmax = min(kmin, 0), max(kmax, 0)
        axes.append(q_on[j] + h[j] * np.arange(kmin, kmax + 1))
    shape = tuple(len(a) for a in axes)
    centre = tuple(int(np.argmin(np.abs(a - q_on[j]))) for a, j in zip(axes, GRID_JOINTS))
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    Q = np.repeat(q_on[None, :], mesh.shape[0], axis=0)
    Q[:, list(GRID_JOINTS)] = mesh
    N, M = Q.shape[0], len(mv)
    CA, CB = np.empty((N, M, 3)), np.empty((N, M, 3))
    valid = np.empty(N, dtype=bool)
    for n in range(N):
        a, b, _ = arm.capsules(Q[n])
        CA[n], CB[n] = a[mv], b[mv]
        valid[n] = arm.ok(a, b)
    CA, CB = CA.reshape(-1, 3), CB.reshape(-1, 3)
    CR = np.tile(R[mv], N)
    # dedupe capsules that coincide across configurations (the upper arm depends on 2 joints)
    key = np.round(np.hstack([CA, CB]), 9)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    UA, UB = np.ascontiguousarray(uniq[:, :3]), np.ascontiguousarray(uniq[:, 3:])
    UR = np.zeros(len(uniq))
    UR[inv] = CR

    def clearance(i):
        """(N,) clearance of every configuration at frame i (capped at CAP_M)."""
        pa, pb, pr, _ = people[i]
        if not len(pr):
            return np.full(N, CAP_M)
        d = np.empty(len(UR))
        min_distance_kernel(UA, UB, UR, np.ascontiguousarray(pa), np.ascontiguousarray(pb), np.ascontiguousarray(pr),
                         CAP_M, d)
        return d[inv].reshape(N, M).min(axis=1)

    cf = {}

    lag = float(np.max(robot.v_max_rad_s[list(GRID_JOINTS)] / (2.0 * robot.a_max_rad_s2[list(GRID_JOINTS)])))

    def c_window(tk):
        """min over the frames in [tk - Δt/2, tk + Δt/2 + lag] (the frame held at the start included)."""
        a = max(int(np.searchsorted(times, tk - 0.5 * DT_S, side="right")) - 1, 0)
        b = int(np.searchsorted(times, tk + 0.5 * DT_S + lag, side="right"))
        out = np.full(N, CAP_M)
        for i in range(a, max(b, a + 1)):
            if i not in cf:
                cf[i] = clearance(i)
            np.minimum(out, cf[i], out=out)
        return out, a, max(b, a + 1)

    t_on = float(times[onset])
    K = int(math.floor((times[-1] - t_on) / DT_S + 1e-9))
    start = int(np.ravel_multi_index(centre, shape))
    c0, _, _ = c_window(t_on)
    V = np.full(N, -np.inf)
    V[start] = c0[start]
    fail_k = 0 if V[start] < margin else None
    for k in range(1, K + 1):
        if fail_k is not None:
            break
        tk = t_on + k * DT_S
        ck, _, _ = c_window(tk)
        G = _dilate(V.reshape(shape)).reshape(-1)
        V = np.where(valid, np.minimum(ck, G), -np.inf)
        if V.max() < margin:
            fail_k = k
    best = float(V.max())
    if fail_k is None:
        return Avoidability(True, "", f"a retreat within the joint limits keeps >= {best:.3f} m (margin "
                            f"{margin:.3f} m) after the person enters the buffer at t = {t_on:.2f} s; fixed "
                            f"geometry >= {fixed_clear:.3f} m", None, None, None, margin, min(best, CAP_M),
                            fixed_clear, t_on)
    # explain: the best configuration left at the failing step, its closest bone in the window
    tk = t_on + fail_k * DT_S
    jb = int(np.argmax(V))
    _, a, b = c_window(tk)
    qa, qb, _ = arm.capsules(Q[jb])
    worst = (math.inf, None, None, None)
    for i in range(a, b):
        pa, pb, pr, lab = people[i]
        if not len(pr):
            continue
        d = _pair_min(qa[mv], qb[mv], R[mv], pa, pb, pr)
        c, p = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[c, p] < worst[0]:
            worst = (float(d[c, p]), lab[p], arm.names[mv[c]], float(times[i]))
    dmin, bone, cap, tb = worst
    if fail_k == 0:
        why = (f"the person enters the buffer at t = {t_on:.2f} s and is within {dmin:.3f} m of {cap} ({bone}) "
               f"{tb - t_on:.3f} s later, before the arm can move a grid cell: no time to react (< {margin:.3f} m)")
    else:
        why = (f"from t = {tk:.2f} s no pose reachable within the joint speed/acceleration limits since the onset "
               f"at {t_on:.2f} s keeps {margin:.3f} m: the best keeps {max(best, -1.0):.3f} m ({bone} at {cap}, t = {tb:.2f} s)")
    return Avoidability(False, "reachability", why, float(tk), bone, cap, margin, max(min(best, CAP_M), -1.0),
                        fixed_clear, t_on)


def _dilate(V: np.ndarray) -> np.ndarray:
    """Max over the 3x3x3 (Chebyshev) neighbourhood, edges not wrapped."""
    out = V.copy()
    for ax in range(V.ndim):
        src = out.copy()
        sl_lo = [slice(None)] * V.ndim
        sl_hi = [slice(None)] * V.ndim
        sl_lo[ax], sl_hi[ax] = slice(0, -1), slice(1, None)
        np.maximum(out[tuple(sl_lo)], src[tuple(sl_hi)], out=out[tuple(sl_lo)])
        np.maximum(out[tuple(sl_hi)], src[tuple(sl_lo)], out=out[tuple(sl_hi)])
    return out


def analyse_motion(motion, **kw) -> Avoidability:
    """:func:`analyse` on a :class:`~app.sim.motions.Motion`'s noise-free frames."""
    return analyse(motion.reference_frames, **kw)


__all__ = ["Avoidability", "analyse", "analyse_motion", "nominal_q", "DT_S", "CAP_M"]
