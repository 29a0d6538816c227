"""Typed records the engine hands to the API, the UI, the drives and replay (one direction: the
loop produces them, everything else reads them). ``to_json()`` gives the wire form that crosses
the process boundary and the HTTP API."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import numpy as np

from app.risk.space import KIND_NAMES


@dataclass(frozen=True)
class ActivePair:
    """One active row of J (a pair inside its buffer) at the tick a snapshot was drawn from."""

    robot_capsule: str  # e.g. "link5#0", or the joint name for a joint-limit row
    other: str  # "body1:ElbowRight-WristRight", "obstacle0", "link3#0" or "upper_limit"/"lower_limit"
    kind: int  # app.risk.space.KIND_*
    r: float  # eq 5
    r_plus: float  # eq 3
    x_robot_m: tuple | None  # witness point on the robot (None for joint rows)
    x_other_m: tuple | None

    @property
    def label(self) -> str:
        return f"{self.robot_capsule}~{self.other}" if self.kind < 2 else f"{self.robot_capsule}:{self.other}"

    @staticmethod
    def from_json(d: dict) -> ActivePair:
        xr, xo = d.get("x_robot"), d.get("x_other")
        return ActivePair(str(d.get("robot_capsule", "")), str(d.get("other", "")), int(d.get("kind", 0)),
                          float(d["r"]) if d.get("r") is not None else float("nan"),
                          float(d["r_plus"]) if d.get("r_plus") is not None else float("nan"),
                          None if xr is None else tuple(map(float, xr)), None if xo is None else tuple(map(float, xo)))

    def to_json(self) -> dict:
        return {"pair": self.label, "robot_capsule": self.robot_capsule, "other": self.other, "kind": self.kind,
                "kind_name": KIND_NAMES[self.kind], "r": self.r, "r_plus": self.r_plus,
                "x_robot": None if self.x_robot_m is None else list(self.x_robot_m),
                "x_other": None if self.x_other_m is None else list(self.x_other_m)}


@dataclass(frozen=True)
class RobotState:
    """The loop's newest commanded state (app.runtime.state_buffer)."""

    tick: int
    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    stale_braking: bool

    def to_json(self) -> dict:
        return {"tick": self.tick, "t_s": self.t_s, "q": self.q_rad.tolist(), "qd": self.qd_rad_s.tolist(),
                "stale_braking": self.stale_braking}


SKELETON_STATES = ("simulated", "waiting", "tracking", "stale")


@dataclass(frozen=True)
class SkeletonStatus:
    """What the snapshot says about the person tracking.

    ``state``: ``"simulated"`` (a simulated person: never stale), ``"waiting"`` (a live source
    before its first frame: the arm holds, the UI says "waiting for the first frame"),
    ``"tracking"`` or ``"stale"`` (a live source with no frame for ``stale_after_s``: the arm
    brakes). ``stale`` stays the safety flag the loop acts on (a live source without any frame
    is stale too)."""

    source: str = "?"
    state: str = "waiting"
    stale: bool = False
    frame_age_s: float | None = None
    bodies: tuple = ()  # the ids of the people in the newest frame
    frames: int = 0
    rejected: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"source": self.source, "state": self.state, "frame_age_s": self.frame_age_s, "stale": self.stale,
                "bodies": list(self.bodies), "frames": self.frames, "rejected": self.rejected}

    @staticmethod
    def from_json(d: dict | None) -> SkeletonStatus:
        d = d or {}
        bodies = d.get("bodies", 0)
        return SkeletonStatus(str(d.get("source", "?")), str(d.get("state") or ("stale" if d.get("stale") else "tracking")),
                              bool(d.get("stale", False)), d.get("frame_age_s"),
                              tuple(bodies) if isinstance(bodies, (list, tuple)) else tuple(range(int(bodies or 0))),
                              int(d.get("frames", 0) or 0), dict(d.get("rejected") or {}))


@dataclass(frozen=True, eq=False)
class HumanCapsules:
    """The people's capsules of the snapshot's tick, in the robot base frame [m]."""

    a_m: np.ndarray  # (K, 3)
    b_m: np.ndarray  # (K, 3)
    radius_m: np.ndarray  # (K,)
    labels: tuple[str, ...] = ()

    @property
    def count(self) -> int:
        return int(min(self.a_m.shape[0], self.b_m.shape[0], self.radius_m.shape[0]))

    @staticmethod
    def of(obstacles) -> HumanCapsules:
        return HumanCapsules(np.asarray(obstacles.a_m, float).reshape(-1, 3), np.asarray(obstacles.b_m, float).reshape(-1, 3),
                             np.asarray(obstacles.radius_m, float).reshape(-1), tuple(obstacles.labels))

    def to_json(self) -> dict:
        return {"a": self.a_m.tolist(), "b": self.b_m.tolist(), "radius": self.radius_m.tolist(), "labels": list(self.labels)}

    @staticmethod
    def from_json(d: dict | None) -> HumanCapsules:
        d = d or {}

        def arr(x, shape):
            a = np.asarray(x if x is not None else [], dtype=float)
            return a.reshape(shape) if a.size else np.zeros((0, 3) if len(shape) == 2 else (0,))

        return HumanCapsules(arr(d.get("a"), (-1, 3)), arr(d.get("b"), (-1, 3)), arr(d.get("radius"), (-1,)),
                             tuple(str(x) for x in d.get("labels") or ()))


def _vec(x):
    return None if x is None else tuple(float(v) for v in x)


@dataclass(frozen=True, eq=False)
class Snapshot:
    """One tick of the loop as the API, the UI and the drives see it (~30 Hz; app.runtime.publisher).

    Every field is of tick ``tick`` (t = tick·dt): the pose ``q_rad``, the people's capsules, the
    risk (the active pairs as :class:`ActivePair`), the law's region and σ_min (eq 31), the SSM
    margin (ISO/TS 15066), the saturation. :meth:`to_json` is the wire form of ``GET /api/state``
    and of the pipe from the loop's process; :meth:`from_json` reads it back. Fields that need a
    tick's result (``active``, ``tool_m``, ...) are None before the first one (absent on the wire).

    Read-only mapping access (``snap["tick"]``, ``snap.get("region")``) goes through the wire
    form, for readers written against it (scripts, the drives' tests)."""

    tick: int
    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    running: bool = False
    stepping: int = 0
    controller: str = "?"
    task: str = "?"
    scenario: str | None = None
    loop: dict = field(default_factory=dict)
    skeleton: SkeletonStatus = field(default_factory=SkeletonStatus)
    stale_braking: bool = False
    human: HumanCapsules = field(default_factory=lambda: HumanCapsules.from_json(None))
    recording: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    # the law (app.control): region of Fig. 2, its words, σ (eq 31), ψ, b_f (33), SSM
    region: str = "S_o"
    region_words: str = ""
    sigma: tuple = ()
    sigma_min: float | None = None
    psi: tuple = ()
    fault: str | None = None
    ssm_margin_m: float | None = None
    ssm_scale: float = 1.0
    b_f: float | None = None  # these three: None before the first tick's result
    saturated: bool | None = None
    saturation: dict | None = None
    # the risk (eq 3, 5): None before the first evaluation
    r_plus_norm: float | None = None
    min_distance_m: float | None = None
    min_self_distance_m: float | None = None
    active: tuple[ActivePair, ...] | None = None
    # the task
    tool_m: tuple | None = None
    target_m: tuple | None = None
    tracking_error_m: float | None = None

    @functools.cached_property
    def _json(self) -> dict:
        d = {"t_s": self.t_s, "tick": self.tick, "running": self.running, "stepping": self.stepping,
             "controller": self.controller, "task": self.task, "scenario": self.scenario,
             "q": self.q_rad.tolist(), "qd": self.qd_rad_s.tolist(), "loop": self.loop, "skeleton": self.skeleton.to_json(),
             "stale_braking": self.stale_braking, "human": self.human.to_json(), "recording": self.recording,
             "params": self.params, "region": self.region, "region_words": self.region_words,
             "sigma": list(self.sigma), "sigma_min": self.sigma_min, "psi": list(self.psi), "fault": self.fault,
             "ssm_margin_m": self.ssm_margin_m, "ssm_scale": self.ssm_scale}
        if self.saturation is not None:
            d.update(b_f=self.b_f, saturated=self.saturated, saturation=self.saturation)
        if self.active is not None:
            d.update(r_plus_norm=self.r_plus_norm, min_distance_m=self.min_distance_m,
                     min_self_distance_m=self.min_self_distance_m, active=[a.to_json() for a in self.active])
        if self.tool_m is not None:
            d.update(tool_m=list(self.tool_m), target_m=None if self.target_m is None else list(self.target_m),
                     tracking_error_m=self.tracking_error_m)
        return d

    def to_json(self) -> dict:
        """The wire form (plain JSON types; computed once per snapshot: treat it as read-only)."""
        return self._json

    @staticmethod
    def from_json(d: dict) -> Snapshot:
        active = d.get("active")
        return Snapshot(
            tick=int(d.get("tick", 0) or 0), t_s=float(d.get("t_s", 0.0) or 0.0),
            q_rad=np.asarray(d.get("q") or [], float), qd_rad_s=np.asarray(d.get("qd") or [], float),
            running=bool(d.get("running", False)), stepping=int(d.get("stepping", 0) or 0),
            controller=str(d.get("controller", "?")), task=str(d.get("task", "?")), scenario=d.get("scenario"),
            loop=dict(d.get("loop") or {}), skeleton=SkeletonStatus.from_json(d.get("skeleton")),
            stale_braking=bool(d.get("stale_braking", False)), human=HumanCapsules.from_json(d.get("human")),
            recording=dict(d.get("recording") or {}), params=dict(d.get("params") or {}),
            region=str(d.get("region", "S_o")), region_words=str(d.get("region_words", "")),
            sigma=tuple(d.get("sigma") or ()), sigma_min=d.get("sigma_min"), psi=tuple(d.get("psi") or ()),
            fault=d.get("fault"), ssm_margin_m=d.get("ssm_margin_m"), ssm_scale=float(d.get("ssm_scale", 1.0)),
            b_f=d.get("b_f"), saturated=d.get("saturated"), saturation=d.get("saturation"),
            r_plus_norm=d.get("r_plus_norm"), min_distance_m=d.get("min_distance_m"),
            min_self_distance_m=d.get("min_self_distance_m"),
            active=None if active is None else tuple(ActivePair.from_json(a) for a in active),
            tool_m=_vec(d.get("tool_m")), target_m=_vec(d.get("target_m")), tracking_error_m=d.get("tracking_error_m"))

    def replace(self, **changes) -> Snapshot:
        """A copy with some fields changed (the wire form is recomputed)."""
        return replace(self, **changes)

    # read-only mapping access through the wire form
    def __getitem__(self, key: str):
        return self._json[key]

    def get(self, key: str, default=None):
        return self._json.get(key, default)

    def __contains__(self, key) -> bool:
        return key in self._json


def active_pairs(robot, tab, risk, obstacle_labels) -> list[ActivePair]:
    """The active rows of ``risk`` named from the pair table and the obstacles' labels."""
    names = robot.capsules.names
    out = []
    for p, kd, r, rp, xr, xo in zip(risk.pair, risk.kind, risk.r, risk.r_plus, risk.x_robot_m, risk.x_other_m):
        p = int(p)
        if p < tab.n_cart:
            a = names[tab.ia[p]]
            if p < tab.n_obstacle_pairs:
                j = int(tab.obstacle_index[p])
                other = obstacle_labels[j] if 0 <= j < len(obstacle_labels) else f"obstacle{j}"
            else:
                other = names[tab.ib[p]]
        else:
            j = p - tab.n_cart
            a = robot.joint_names[j % robot.n]
            other = "lower_limit" if j < robot.n else "upper_limit"
        out.append(ActivePair(a, other, int(kd), float(r), float(rp), _pt(xr), _pt(xo)))
    return out


def _pt(x):
    return None if not np.all(np.isfinite(x)) else tuple(float(v) for v in x)


@runtime_checkable
class EngineHandle(Protocol):
    """What the API, the UI, the drives and the CLI use of an engine: implemented by the
    in-process :class:`~app.runtime.engine.Engine` and the out-of-process
    :class:`~app.runtime.process.EngineProcess` alike (tests/test_headless.py checks both)."""

    params: dict
    rejects: object  # app.skeleton.format.RejectCounter: the sources count into it

    @property
    def loop_alive(self) -> bool: ...

    def snapshot(self) -> Snapshot | None: ...  # the newest snapshot of one tick (app.runtime.publisher)

    def robot_state(self) -> dict: ...  # RobotState's wire form plus the buffer's sequence number

    def sync_to(self, q_rad) -> dict: ...

    def push_frame(self, frame, source: str = "api") -> None: ...

    def set_params(self, changes: dict) -> dict: ...

    def run_action(self, action: str, steps: int | None = None) -> dict: ...

    def load_scenario(self, name: str) -> dict: ...

    def start_recording(self, path) -> dict: ...

    def stop_recording(self) -> dict: ...

    def recording_status(self) -> dict: ...

    def report(self) -> dict: ...

    def stop(self) -> None: ...
