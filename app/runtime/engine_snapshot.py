"""The engine's snapshot (a part of :class:`~app.runtime.engine.Engine`): the loop hands over the
tick it just ran — result, pose, obstacles of that tick — and the publisher's thread (live) or the
caller (headless) draws one dict from it (app.runtime.publisher), swapped in whole: readers never
see a half-built snapshot."""

from __future__ import annotations

from app.runtime.publisher import capsules_json, tick_fields


class SnapshotSource:
    """The engine's ``snapshot()`` and how the loop publishes it."""

    def _request_publish(self, res):
        """The loop hands the tick it just ran over; the publisher thread (live) builds the dict."""
        state = (res, self.k, self.q, self.qd, self._stale_braking, self._obstacles)
        if self._publisher is not None:
            if res is not None:
                res.detach()  # the publisher's thread reads it while the loop runs the next ticks
            self._publisher.offer(*state)
        else:
            self._publish(*state)

    def _publish(self, res, k=None, q=None, qd=None, stale_braking=None, obstacles=None):
        """Store the snapshot of one tick (by default the newest); every field from that tick."""
        k = self.k if k is None else k
        q = self.q if q is None else q
        qd = self.qd if qd is None else qd
        stale_braking = self._stale_braking if stale_braking is None else stale_braking
        obstacles = self._obstacles if obstacles is None else obstacles
        t = k * self.dt_s
        status = self.human.status(t)
        snap = {
            "t_s": t,
            "tick": k,
            "running": self.running,
            "stepping": self._steps_left,
            "controller": self.params["controller"],
            "task": self.params["task"],
            "scenario": self.scenario_name,
            "q": q.tolist(),
            "qd": qd.tolist(),
            "loop": {**self._loop_stats.summary(self.config.rate_hz, self.config.realtime), "timer_slack": self.timer_slack},
            "skeleton": {
                "source": self.config.source,
                "frame_age_s": None if self._last_frame_tick is None else (k - self._last_frame_tick) * self.dt_s,
                "stale": self._is_stale(k),
                "bodies": status.get("bodies", 0),
                "frames": self._frames_applied,
                "rejected": self.rejects.snapshot().to_json(),
            },
            "stale_braking": stale_braking,
            "human": capsules_json(obstacles),
            "recording": self.recording_status(),
            "params": dict(self.params),
        }
        snap.update(tick_fields(self.robot, self._tick.risk_space, res, obstacles, stale_braking))
        self._snapshot = snap

    def snapshot(self) -> dict:
        return self._snapshot
