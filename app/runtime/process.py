"""The control loop in a process of its own (``riskspace serve``).

Measured with the loop as a thread beside the API and the UI (``riskspace serve``, 1 kHz, three
clients polling ``/api/state`` at 100 Hz): 10 % of the ticks overran, p99 jitter 1.6 ms — the
GIL hands the loop's thread over to the web threads for milliseconds at a time. In its own
process the loop owns its interpreter; this module is the thin, one-way plumbing:

* commands go down a pipe and come back answered (errors included, re-raised here);
* skeleton frames go down a queue (dropped and counted if the child falls behind);
* the child pushes its latest snapshot up another pipe at ~30 Hz, in its wire form
  (:meth:`~app.runtime.contracts.Snapshot.to_json`); this side reads it back into a
  :class:`~app.runtime.contracts.Snapshot`.

:class:`EngineProcess` offers the same interface the API and the UI use on an in-process
:class:`~app.runtime.engine.Engine`, so both work with either.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
import time

from app.errors import RiskspaceError
from app.runtime.contracts import SkeletonStatus, Snapshot
from app.runtime.rt import demote_current_thread, promote_process
from app.skeleton.format import RejectCounter, merge_reject_json

_SNAPSHOT_POLL_S = 0.008


def _child_main(config, params, cmd, snap_out, frames, state_buf):
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops us in order
    from app.runtime.engine import Engine
    from app.runtime.state_buffer import RobotStateBuffer

    priority = promote_process()

    try:
        eng = Engine(config, params)
        eng.state_out = RobotStateBuffer(eng.robot.n, state_buf)
        eng.start()
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        cmd.send(("err", exc))
        return
    cmd.send(("ok", {"params": dict(eng.params), "scenario": eng.scenario_name, "priority": priority}))
    stop = threading.Event()

    def pump_frames():
        demote_current_thread()
        while not stop.is_set():
            try:
                item = frames.get(timeout=0.2)
            except queue.Empty:
                continue
            if item is None:
                return
            eng.push_frame(*item)

    def pump_snapshots():
        demote_current_thread()
        last = None
        while not stop.is_set():
            s = eng.snapshot()
            if s is not last:
                try:
                    snap_out.send(s.to_json())
                except (OSError, ValueError):
                    return
                last = s
            # a new one is looked for every few ms (an identity check: no work for the loop), so
            # a snapshot leaves within ~_SNAPSHOT_POLL_S of being published, not a period later
            time.sleep(_SNAPSHOT_POLL_S)

    threads = [threading.Thread(target=f, daemon=True) for f in (pump_frames, pump_snapshots)]
    for t in threads:
        t.start()
    while True:
        try:
            name, args = cmd.recv()
        except (EOFError, OSError):  # the parent went away: stop (drives disarm on stop)
            name, args = "stop", ()
        if name == "stop":
            stop.set()
            eng.stop()
            try:
                cmd.send(("ok", None))
            except (OSError, ValueError):
                pass
            return
        try:
            attr = getattr(eng, name)
            result = attr(*args) if callable(attr) else attr
            cmd.send(("ok", result))
        except Exception as exc:  # noqa: BLE001 - handed back to the caller
            cmd.send(("err", exc))


class EngineProcess:
    """The engine in a child process, seen through the Engine's public interface."""

    def __init__(self, config, params: dict | None = None, start_timeout_s: float = 120.0):
        ctx = mp.get_context("spawn")
        self._cmd, child_cmd = ctx.Pipe()
        self._snap_in, child_snap = ctx.Pipe(duplex=False)
        self._frames = ctx.Queue(maxsize=2000)
        from app.robot.model import RobotModel
        from app.runtime.state_buffer import RobotStateBuffer

        self.robot = RobotModel()
        self._state_buf = ctx.RawArray("d", RobotStateBuffer.size(self.robot.n))
        self.state_out = RobotStateBuffer(self.robot.n, self._state_buf)
        self._proc = ctx.Process(target=_child_main, args=(config, params or {}, child_cmd, child_snap, self._frames, self._state_buf),
                                 name="riskspace-loop", daemon=True)
        self._lock = threading.Lock()
        self.config = config
        self.rejects = RejectCounter()  # frames refused in this process (API, sources)
        self.dropped_frames = 0
        self._snapshot: Snapshot | None = None
        self._first_snapshot = threading.Event()
        self._merged = None  # (key, received snapshot, merged snapshot): snapshot() answers the same object
        self._proc.start()
        t0 = time.monotonic()
        while not self._cmd.poll(0.1):
            if not self._proc.is_alive() or time.monotonic() - t0 > start_timeout_s:
                self._proc.kill()
                raise RiskspaceError(f"the control loop process did not start (exit code {self._proc.exitcode})")
        try:
            status, info = self._cmd.recv()
        except EOFError as exc:
            raise RiskspaceError("the control loop process died while starting") from exc
        if status == "err":
            raise info
        self.params = info["params"]
        self.scenario_name = info["scenario"]
        self.priority = info["priority"]
        self._alive = True
        self._rx = threading.Thread(target=self._receive_snapshots, name="snapshots", daemon=True)
        self._rx.start()
        self._first_snapshot.wait(10.0)  # the child sends its first one at once: snapshot() is then never None

    # ---------------------------------------------------------------- plumbing
    def _call(self, name: str, *args, timeout_s: float = 10.0):
        with self._lock:
            if not self._proc.is_alive():
                raise RiskspaceError("the control loop process is not running")
            self._cmd.send((name, args))
            if not self._cmd.poll(timeout_s):
                raise RiskspaceError(f"the control loop did not answer {name} in time")
            status, result = self._cmd.recv()
        if status == "err":
            raise result
        return result

    def _receive_snapshots(self):
        while True:
            try:
                snap = Snapshot.from_json(self._snap_in.recv())
            except (EOFError, OSError):
                self._alive = False
                self._first_snapshot.set()
                return
            self.params = snap.params or self.params
            self.scenario_name = snap.scenario
            self._snapshot = snap
            self._first_snapshot.set()

    # ---------------------------------------------------------------- the Engine's interface
    @property
    def loop_alive(self) -> bool:
        return self._alive and self._proc.is_alive()

    def snapshot(self) -> Snapshot | None:
        snap = self._snapshot
        if snap is None:
            return None
        key = (id(snap), self.rejects.total, self.dropped_frames)
        cached = self._merged
        if cached is not None and cached[0] == key and cached[1] is snap:
            return cached[2]  # the same object again: readers can tell a new snapshot by identity
        sk = snap.skeleton
        # the sources count in this process, the loop's human model in its own: one tally of both
        queue_full = {"rejected": self.dropped_frames, "by_reason": {"queue_full": self.dropped_frames}} if self.dropped_frames else {}
        rejected = merge_reject_json(sk.rejected, self.rejects.snapshot().to_json(), queue_full)
        out = snap.replace(skeleton=SkeletonStatus(sk.source, sk.state, sk.stale, sk.frame_age_s, sk.bodies, sk.frames, rejected),
                           loop={**snap.loop, "process": "own process", "priority": self.priority})
        self._merged = (key, snap, out)
        return out

    def robot_state(self) -> dict:
        """Read straight from shared memory: no round trip to the loop's process."""
        return self.state_out.read()

    def sync_to(self, q_rad) -> dict:
        return self._call("sync_to", list(map(float, q_rad)))

    def push_frame(self, frame, source: str = "api") -> None:
        try:
            self._frames.put_nowait((frame, source))
        except queue.Full:
            self.dropped_frames += 1

    def set_params(self, changes: dict) -> dict:
        values = self._call("set_params", changes)
        self.params = values
        return values

    def run_action(self, action: str, steps=None) -> dict:
        return self._call("run_action", action, steps)

    def load_scenario(self, name: str) -> dict:
        out = self._call("load_scenario", name)
        self.scenario_name = name
        return out

    def start_recording(self, path) -> dict:
        return self._call("start_recording", path)

    def stop_recording(self) -> dict:
        return self._call("stop_recording", timeout_s=30.0)

    def recording_status(self) -> dict:
        return self._call("recording_status")

    def report(self) -> dict:
        rep = self._call("report")
        rep["rejected_frames"] = rep.get("rejected_frames", 0) + self.rejects.total + self.dropped_frames
        return rep

    def call(self, name: str, *args):
        """Any other method of the engine (e.g. the drive streamer's), run in the loop's process."""
        return self._call(name, *args)

    def stop(self) -> None:
        if self._proc.is_alive():
            try:
                self._call("stop", timeout_s=10.0)
            except (RiskspaceError, OSError, EOFError):
                pass
            self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
        self._alive = False
