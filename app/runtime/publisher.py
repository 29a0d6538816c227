"""The ~30 Hz snapshot: one tick's state, drawn into one :class:`~app.runtime.contracts.Snapshot`
for the API, the UI and the drives.

The loop offers ``(result, tick, q, qd, braking, obstacles)`` of the tick it just ran — nothing
read later — and :class:`Publisher`'s thread (live) or the caller (headless) builds the snapshot
from exactly that, so every part of a snapshot (pose, capsules, risk lines, region, pairs) is of
one tick. Active pairs are :class:`~app.runtime.contracts.ActivePair` records.

The labels say what is true (:func:`skeleton_status`): a simulated person is never stale, a live
source before its first frame is "waiting", and the source names the scenario that runs now.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from app.control.regions import REGION_WORDS
from app.geometry.capsules import ObstacleCapsules
from app.runtime.contracts import HumanCapsules, SkeletonStatus, Snapshot, active_pairs
from app.runtime.rt import demote_current_thread

SNAPSHOT_HZ = 30.0


class Publisher:
    """Builds the snapshot off the loop thread from the newest offer (older ones are dropped)."""

    def __init__(self, build):
        self._build = build  # (res, k, q, qd, braking, obstacles) -> None (stores the snapshot)
        self._slot = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="publisher", daemon=True)

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop.set()
        self._thread.join(2.0)

    def offer(self, *tick_state):
        self._slot = tick_state  # fresh arrays each tick (never mutated): no copy needed

    def _run(self):
        demote_current_thread()  # normal priority, off the loop's CPU (app.runtime.rt)
        while not self._stop.is_set():
            slot, self._slot = self._slot, None
            if slot is not None:
                try:
                    self._build(*slot)
                except Exception:  # noqa: BLE001 - a snapshot glitch must not kill the publisher
                    pass
            time.sleep(1.0 / (2 * SNAPSHOT_HZ))


def skeleton_status(config_source: str, scenario: str | None, simulated: bool, tick: int, dt_s: float,
                    last_frame_tick: int | None, stale_after_s: float, bodies: tuple, frames: int, rejected: dict) -> SkeletonStatus:
    """The tracking line of a snapshot at ``tick``. A simulated person is never stale and its
    source is the scenario loaded now (``sim:NAME``); a live source with no frame yet is
    "waiting" (and stale for the loop, which holds the arm); otherwise stale after ``stale_after_s``."""
    age = None if last_frame_tick is None else max(0, tick - last_frame_tick) * dt_s
    if simulated:
        source = f"sim:{scenario}" if scenario else config_source
        return SkeletonStatus(source, "simulated", False, age, bodies, frames, rejected)
    stale = age is None or age > stale_after_s
    state = "waiting" if last_frame_tick is None else ("stale" if stale else "tracking")
    return SkeletonStatus(config_source, state, stale, age, bodies, frames, rejected)


def build_snapshot(robot, risk_space, res, *, tick: int, dt_s: float, q, qd, stale_braking: bool,
                   obstacles: ObstacleCapsules, skeleton: SkeletonStatus, running: bool, stepping: int, params: dict,
                   scenario: str | None, loop: dict, recording: dict) -> Snapshot:
    """The snapshot of tick ``tick``: the pose, the people and the tick's result, all of that tick."""
    return Snapshot(tick=int(tick), t_s=tick * dt_s, q_rad=np.array(q, dtype=float), qd_rad_s=np.array(qd, dtype=float),
                    running=bool(running), stepping=int(stepping), controller=str(params["controller"]),
                    task=str(params["task"]), scenario=scenario, loop=loop, skeleton=skeleton,
                    stale_braking=bool(stale_braking), human=HumanCapsules.of(obstacles), recording=recording,
                    params=dict(params), **tick_fields(robot, risk_space, res, obstacles, stale_braking))


def tick_fields(robot, risk_space, res, obstacles: ObstacleCapsules, braking: bool) -> dict:
    """The :class:`Snapshot` fields that come from one tick's result (the law, the risk, the task)."""
    if res is None:
        return {"region": "S_o", "region_words": "stopped: no fresh skeleton" if braking else REGION_WORDS["S_o"],
                "sigma": (), "sigma_min": None, "psi": (), "fault": None, "ssm_margin_m": None,
                "ssm_scale": 0.0 if braking else 1.0}
    out, risk, task = res.out, res.risk, res.task
    snap = {
        "region": out.region, "region_words": REGION_WORDS[out.region], "sigma": tuple(out.sigma.tolist()),
        "sigma_min": None if not out.sigma.size else float(out.sigma.min()), "psi": tuple(out.psi.tolist()),
        "b_f": float(out.b_f), "saturated": bool(out.saturated), "saturation": out.saturation.to_json(robot.joint_names),
        "fault": out.fault, "ssm_margin_m": finite(res.ssm.margin_m), "ssm_scale": float(res.ssm.scale),
    }
    if risk is not None:
        tab = risk_space.table(obstacles.count)
        snap.update(
            r_plus_norm=float(risk.r_plus_norm),
            min_distance_m=finite(risk.min_obstacle_distance_m),
            min_self_distance_m=finite(risk.min_self_distance_m),
            active=tuple(active_pairs(robot, tab, risk, obstacles.labels)),
        )
    if task is not None:
        snap.update(tool_m=tuple(task.x_m.tolist()), target_m=tuple(task.ref.x_m.tolist()),
                    tracking_error_m=float(task.tracking_error_m))
    return snap


def capsules_json(obs: ObstacleCapsules) -> dict:
    return {"a": obs.a_m.tolist(), "b": obs.b_m.tolist(), "radius": obs.radius_m.tolist(), "labels": list(obs.labels)}


def finite(x: float):
    return float(x) if np.isfinite(x) else None
