"""Typed records the engine hands to the API, the UI, the drives and replay (one direction: the
loop produces them, everything else reads them). ``to_json()`` gives the wire form that crosses
the process boundary and the HTTP API."""

from __future__ import annotations

from dataclasses import dataclass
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

    def snapshot(self) -> dict: ...  # the newest snapshot of one tick (app.runtime.publisher)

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
