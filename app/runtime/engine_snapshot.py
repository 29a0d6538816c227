"""The engine's snapshot (a part of :class:`~app.runtime.engine.Engine`): the loop hands over the
tick it just ran — result, pose, obstacles of that tick — and the publisher's thread (live) or the
caller (headless) draws one Snapshot from it (app.runtime.publisher), swapped in whole: readers never
see a half-built snapshot."""

from __future__ import annotations

from app.runtime.publisher import build_snapshot, skeleton_status


class SnapshotSource:
    """The engine's ``snapshot()`` and how the loop publishes it."""

    def _request_publish(self, res, k=None, q=None, qd=None):
        """The loop hands the tick it just ran over — its result and the pose (tick ``k``, ``q``,
        ``qd``) that result was computed at, so the snapshot never mixes two poses; the publisher
        thread (live) builds the Snapshot."""
        state = (res, self.k if k is None else k, self.q if q is None else q, self.qd if qd is None else qd,
                 self._stale_braking, self._obstacles)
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
        status = self.human.status(k * self.dt_s)
        skeleton = skeleton_status(self.config.source, self.scenario_name, self.simulated_person, k, self.dt_s,
                                   self._last_frame_tick, self.config.stale_after_s, tuple(status.get("bodies") or ()),
                                   self._frames_applied, self.rejects.snapshot().to_json())
        loop = {**self._loop_stats.summary(self.config.rate_hz, self.config.realtime), "timer_slack": self.timer_slack}
        snap = build_snapshot(self.robot, self._tick.risk_space, res, tick=k, dt_s=self.dt_s, q=q, qd=qd,
                              stale_braking=stale_braking, obstacles=obstacles, skeleton=skeleton, running=self.running,
                              stepping=self._steps_left, params=self.params, scenario=self.scenario_name,
                              loop=loop, recording=self.recording_status())
        self._snapshot = snap
        rec = self._recorder  # the Foxglove channels are drawn from it on the recorder's thread
        if rec is not None:
            rec.put_snapshot(snap)

    def snapshot(self):
        """The newest :class:`~app.runtime.contracts.Snapshot` (immutable, swapped in whole)."""
        return self._snapshot
