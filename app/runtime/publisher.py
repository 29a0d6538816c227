"""The ~30 Hz snapshot: one tick's state, drawn into one dict for the API, the UI and the drives.

The loop offers ``(result, tick, q, qd, braking, obstacles)`` of the tick it just ran — nothing
read later — and :class:`Publisher`'s thread (live) or the caller (headless) builds the snapshot
from exactly that, so every part of a snapshot (pose, capsules, risk lines, region, pairs) is of
one tick. Active pairs are :class:`~app.runtime.contracts.ActivePair` records in their wire form.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from app.control.regions import REGION_WORDS
from app.geometry.capsules import ObstacleCapsules
from app.runtime.contracts import active_pairs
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


def tick_fields(robot, risk_space, res, obstacles: ObstacleCapsules, braking: bool) -> dict:
    """The part of a snapshot that comes from one tick's result (the law, the risk, the task)."""
    if res is None:
        return {"region": "S_o", "region_words": "stopped: no fresh skeleton" if braking else REGION_WORDS["S_o"],
                "sigma": [], "sigma_min": None, "psi": [], "fault": None, "ssm_margin_m": None,
                "ssm_scale": 0.0 if braking else 1.0}
    out, risk, task = res.out, res.risk, res.task
    snap = {
        "region": out.region, "region_words": REGION_WORDS[out.region], "sigma": out.sigma.tolist(),
        "sigma_min": None if not out.sigma.size else float(out.sigma.min()), "psi": out.psi.tolist(), "b_f": out.b_f,
        "saturated": out.saturated, "saturation": out.saturation.to_json(robot.joint_names), "fault": out.fault,
        "ssm_margin_m": finite(res.ssm.margin_m), "ssm_scale": res.ssm.scale,
    }
    if risk is not None:
        tab = risk_space.table(obstacles.count)
        snap.update(
            r_plus_norm=risk.r_plus_norm,
            min_distance_m=finite(risk.min_obstacle_distance_m),
            min_self_distance_m=finite(risk.min_self_distance_m),
            active=[a.to_json() for a in active_pairs(robot, tab, risk, obstacles.labels)],
        )
    if task is not None:
        snap.update(tool_m=task.x_m.tolist(), target_m=task.ref.x_m.tolist(), tracking_error_m=task.tracking_error_m)
    return snap


def capsules_json(obs: ObstacleCapsules) -> dict:
    return {"a": obs.a_m.tolist(), "b": obs.b_m.tolist(), "radius": obs.radius_m.tolist(), "labels": list(obs.labels)}


def finite(x: float):
    return float(x) if np.isfinite(x) else None
