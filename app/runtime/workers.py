"""Work beside the real-time loop: the human model on incoming frames (and the simulated person's
frames), so the 30 Hz skeleton work never lands inside a 1 ms tick."""

from __future__ import annotations

import queue
import threading

from app.runtime.rt import demote_current_thread
from app.skeleton.format import FrameError


class SkeletonWorker:
    """Runs the human model on incoming frames (and generates the simulated person's frames)
    beside the loop, so the 30 Hz skeleton work never lands inside a 1 ms tick."""

    def __init__(self, human, inbox: queue.SimpleQueue, rejects, now_s):
        self.human = human
        self._now_s = now_s  # the loop's tick time: the filter and staleness run on one clock
        self._inbox = inbox  # (frame, source) from sources, or (_SIM, (scenario, t, points))
        self._rejects = rejects
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="skeleton", daemon=True)

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop.set()
        self._inbox.put((None, None))  # wake it
        self._thread.join(2.0)

    def request_sim(self, scenario, t_s: float, robot_points):
        self._inbox.put((_SIM, (scenario, t_s, robot_points)))

    def results(self):
        if self._out.empty():  # the usual tick: nothing new, no generator, no exception
            return ()
        return self._drain()

    def _drain(self):
        while True:
            try:
                yield self._out.get_nowait()
            except queue.Empty:
                return

    def _process(self, frame, source):
        try:
            self._out.put((frame, source, self.human.update(frame, self._now_s())))
        except FrameError as exc:
            self._rejects.reject(exc)

    def _run(self):
        demote_current_thread()  # normal priority, off the loop's CPU (app.runtime.rt)
        while not self._stop.is_set():
            try:
                a, b = self._inbox.get(timeout=0.5)  # blocks: no polling, no GIL taken while idle
            except queue.Empty:
                continue
            if a is _SIM:
                scenario, t_s, pts = b
                self._process(scenario.frame_at(t_s, pts), "sim")
            elif a is not None:
                self._process(a, b)


_SIM = object()
