"""How skeleton frames reach the loop (a part of :class:`~app.runtime.engine.Engine`).

Frames reach the controller at a tick, and that tick is recorded. Live (a
:class:`~app.runtime.workers.SkeletonWorker` exists) the worker already ran the human model on
the frame and the loop only adopts its result; headless and in replay the human model runs in the
loop; a file's frames are applied at the ticks of their stamps (app.runtime.schedule). Either way
the obstacles are a function of the frame sequence, so a replay matches the run. Stale tracking
(no frame for ``stale_after_s``) is judged on ticks.
"""

from __future__ import annotations

import queue

import numpy as np

from app.geometry.capsules import ObstacleCapsules
from app.skeleton.format import FrameError
from app.skeleton.human_model import HumanModel


class FrameIntake:
    """The engine's frame handling; its state (``human``, ``_obstacles``, ``_last_frame``,
    ``_frames_applied``, ``_last_frame_tick``) lives on the engine, which the loop thread owns."""

    def _build_human_model(self):
        T = None if self.config.T_robot_camera is None else np.asarray(self.config.T_robot_camera, float)
        self.human = HumanModel(T_robot_camera=T, stale_after_s=self.config.stale_after_s)
        self._obstacles = ObstacleCapsules.empty()
        if getattr(self, "_worker", None) is not None:
            self._worker.human = self.human

    def _is_stale(self, k: int) -> bool:
        last = self._last_frame_tick
        return last is None or (k - last) * self.dt_s > self.config.stale_after_s

    def _take_frames(self, t: float):
        """Skeleton frames reach the controller here, at a tick that is recorded.

        Live (a worker thread exists): the worker already ran the human model on the frame; the
        loop only adopts its result. Headless and replay: the human model runs here, in the loop.
        Either way the obstacles are a function of the frame sequence, so replay matches."""
        if self.replaying:
            return
        want_sim = self._scenario is not None and self.k % self._sim_period == 0
        if self._worker is not None:  # the simulated person's next frame is asked for after the tick
            for frame, source, obstacles in self._worker.results():
                self._adopt(frame, source, obstacles)
            return
        if want_sim:
            self._apply_frame(self._scenario.frame_at(t, self._robot_points()), "sim")
        if self._schedule is not None:
            self._schedule_i, due = self._schedule.due(self._schedule_i, self.k)
            for frame in due:
                self._apply_frame(frame, self._schedule.source)
        while True:
            try:
                frame, src = self._inbox.get_nowait()
            except queue.Empty:
                break
            self._apply_frame(frame, src)

    def apply_recorded_frame(self, frame, source: str):
        """Replay: apply a recorded frame at the current tick (as the live run did)."""
        self._apply_frame(frame, source)

    def _apply_frame(self, frame, source: str):
        try:
            obstacles = self.human.update(frame, self.k * self.dt_s)
        except FrameError as exc:  # e.g. a camera-frame skeleton without extrinsics: counted, not fatal
            self.rejects.reject(exc)
            return
        self._adopt(frame, source, obstacles)

    def _adopt(self, frame, source: str, obstacles):
        self._obstacles = obstacles
        self._last_frame = (frame, source)
        self._frames_applied += 1
        self._last_frame_tick = self.k
        if self._recorder is not None:  # the frame's JSON only when something records it
            self._record("/skeleton", {"source": source, "frame": frame.to_json()})

    def _robot_points(self) -> np.ndarray:
        kin = self.robot.kinematics(self.q, self.qd)
        a, b = self.robot.capsules_world(kin)
        return np.vstack([b[-1], a[-1], a[-2]])  # tool tip, wrist, elbow
