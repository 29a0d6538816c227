"""Recording a run (a part of :class:`~app.runtime.engine.Engine`): start and stop on the loop
thread, so the file's first record, its metadata and the person's filter restart land between two
ticks; the recorder's writer thread does the I/O (app.runtime.recording)."""

from __future__ import annotations

from app.errors import RiskspaceError
from app.runtime.recording import FORMAT, Recorder


class RecordingControl:
    """The engine's recording commands and its ``/meta`` record."""

    def start_recording(self, path) -> dict:
        def apply():
            if self._recorder is not None and self._recorder.active:
                raise RiskspaceError(f"already recording to {self._recorder.path}")
            try:
                rec = Recorder(path, robot=self.robot)  # robot: the Foxglove channels' arm
            except OSError as exc:
                raise RiskspaceError(f"cannot record to {path}: {exc}") from exc
            self._recorder = rec
            rec.put("/meta", self.k, self.k * self.dt_s, self._meta())
            # start the person's filter fresh (its history is not in the file), and re-apply the
            # newest frame at once so the person never vanishes from the controller's view
            self._build_human_model()
            self._record("/commands", {"action": "human_reset", "arg": None})
            self._state_jumped()  # cbf: solve on the recording's first tick, as its replay will
            if self._last_frame is not None:
                self._apply_frame(*self._last_frame)
            return rec.status()

        return self.submit(apply)

    def stop_recording(self) -> dict:
        def apply():
            rec = self._recorder
            if rec is None:
                raise RiskspaceError("not recording")
            rec.put("/report", self.k, self.k * self.dt_s, {"report": self.report()})
            self._recorder = None
            return rec

        rec = self.submit(apply)
        rec.close()
        self._last_recording = rec.status()
        return self._last_recording

    def recording_status(self) -> dict:
        rec = self._recorder
        if rec is not None:
            st = rec.status()
            if rec.error:  # the writer gave up (disk full...): drop it, keep the reason
                self._recorder = None
                self._last_recording = st
            return st
        return self._last_recording or {"active": False}

    def _record(self, channel: str, payload: dict):
        if self._recorder is not None:
            self._recorder.put(channel, self.k, self.k * self.dt_s, payload)

    def _meta(self) -> dict:
        return {
            "format": FORMAT,
            "robot": self.robot.dh.name,
            "rate_hz": self.config.rate_hz,
            "dt_s": self.dt_s,
            "seed": self.config.seed,
            "scenario": self.scenario_name,
            "source": self.config.source,
            "stale_after_s": self.config.stale_after_s,
            "T_robot_camera": self.config.T_robot_camera,
            "params": dict(self.params),
            "tick": self.k,
            "q": self.q.tolist(),
            "qd": self.qd.tolist(),
            "task_phase_s": self.task_phase_s,
            "ssm_scale": self._ssm_scale,
            "joint_limits": self.limits.to_json(),
            "running": self.running,
        }
