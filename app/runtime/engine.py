"""The engine: the control loop — its commands and run state — composed of single-concept parts:

    skeleton frames (sources' threads, or the simulated scenario) ──▶ inbox ──▶ SkeletonWorker
    inbox + commands ──(between ticks)──▶ human model ──▶ ClosedLoop (app.sim.closed_loop: tick,
        bounded command, integrator, report) ──▶ RobotStateBuffer, recorder queue, Publisher

* app.runtime.controllers — the tick built from the parameters (rebuilt only where they changed);
* app.sim.closed_loop — the pure step (shared with the paper's simulations);
* app.runtime.state_buffer — the newest q, q̇ for the drives (a seqlock, shared memory live);
* app.runtime.workers — the human model beside the loop;
* app.runtime.publisher — the ~30 Hz snapshot of one tick; app.runtime.contracts its records;
* app.runtime.loop_stats — jitter, compute time, overruns.

The loop thread owns all mutable state. Other threads (API, UI, sources) only put commands and
frames on queues and read the latest published :class:`Snapshot` (an immutable dict swap), so a
parameter change lands atomically between two ticks and nothing waits on I/O inside the loop.

Time: the loop's clock is the tick counter (``t = k dt``). Skeleton frames are applied at the
tick that drains them, and that tick is recorded; replaying the recorded frames, parameter
changes and commands at their ticks reproduces the run bit for bit.

Stale tracking: with a live source, no frame for ``stale_after_s`` (default 0.2 s) is a safe
state: the arm brakes to rest with bounded deceleration, the state says why, and it resumes by
itself when fresh frames arrive (braking is not latched: the law keeps it away from the last
known person meanwhile would be unsafe, so it stops).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from app.control.limits import JointLimits
from app.control.regions import REGIONS
from app.errors import ParamError, RiskspaceError
from app.geometry.capsules import ObstacleCapsules
from app.robot.model import RobotModel
from app.runtime import params as P
from app.runtime.controllers import ControllerFactory
from app.runtime.loop_stats import LoopStats, sleep_until
from app.runtime.publisher import SNAPSHOT_HZ, Publisher, capsules_json, tick_fields
from app.runtime.recording import FORMAT, Recorder
from app.runtime.rt import tighten_timer_slack
from app.runtime.state_buffer import RobotStateBuffer
from app.runtime.workers import SkeletonWorker
from app.sim.closed_loop import ClosedLoop
from app.sim.integrator import integrate
from app.sim.report import ReportAccumulator
from app.skeleton.format import FrameError, RejectCounter
from app.skeleton.human_model import HumanModel

STATE_RECORD_HZ = 100.0
SKELETON_HZ = 30.0
ACTIONS = ("start", "pause", "reset", "step")
MAX_STEPS = 10_000  # per "step" command (the API answers 422 beyond)
STEP_CHUNK = 50  # ticks advanced per loop iteration while stepping: the loop keeps answering commands
STEP_WAIT_S = 60.0  # a step call waits at most this long for its ticks (10 000 take ~0.2 s live)
#: refused while the drives are armed (they would move the real arm hard): these actions, a
#: scenario, and a change of these parameters
ARMED_REFUSED_ACTIONS = ("reset", "step")
ARMED_REFUSED_PARAMS = ("task", "controller")
DISARM_FIRST = "the drives are armed: disarm first (it would move the real arm)"


@dataclass(frozen=True)
class EngineConfig:
    rate_hz: float = 1000.0
    realtime: bool = True
    seed: int = 0
    scenario: str | None = "exp2"  # simulated person, or None for a live source
    source: str = "sim:exp2"  # description only (the CLI spec)
    stale_after_s: float = 0.2
    T_robot_camera: tuple | None = None  # 4x4 robot <- camera, as nested tuples
    autostart: bool = True
    noise_m: float = 0.0  # simulated sensor: Gaussian joint noise [m]
    latency_s: float = 0.0  # simulated sensor: the frame at t shows the pose at t - latency
    #: tighter joint limits (q_min, q_max, v_max, a_max tuples, NaN = the DH file's), e.g. the
    #: drives file's: the engine enforces the tighter of these and the DH file's
    joint_limits: tuple | None = None

    def __post_init__(self):
        if not (isinstance(self.rate_hz, (int, float)) and 10.0 <= self.rate_hz <= 50_000.0):
            raise ParamError("rate_hz", f"must be in [10, 50000] Hz, got {self.rate_hz!r}")
        if not (0.01 <= self.stale_after_s <= 10.0):
            raise ParamError("stale_after_s", f"must be in [0.01, 10] s, got {self.stale_after_s!r}")


class Engine:
    def __init__(self, config: EngineConfig | None = None, params: dict | None = None, robot: RobotModel | None = None):
        self.config = config or EngineConfig()
        self.robot = robot or RobotModel()
        self.dt_s = 1.0 / self.config.rate_hz
        self._sim_period = max(1, int(round(1.0 / (SKELETON_HZ * self.dt_s))))  # ticks between simulated frames
        self.params = P.apply_changes(P.defaults(), params or {})
        self.limits = JointLimits.of_robot(self.robot)
        if self.config.joint_limits is not None:
            self.limits = self.limits.tighter(*self.config.joint_limits)
        self.rejects = RejectCounter()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()  # (frame, source label) from sources
        self._cmds: queue.SimpleQueue = queue.SimpleQueue()  # (fn, done Event, result holder)
        self._steps_idle = threading.Event()  # set while no "step" command is being worked off
        self._direct = threading.RLock()  # commands without a loop thread (headless)
        self._snapshot: dict = {}
        self._recorder: Recorder | None = None
        self._last_frame = None
        self.simulated_person = bool(self.config.scenario)
        self._last_recording: dict | None = None
        self._thread: threading.Thread | None = None
        self.timer_slack = "not set (no real-time loop)"  # app.runtime.rt.tighten_timer_slack, in words
        self._stop = threading.Event()
        self.replaying = False  # replay feeds recorded frames; no scenario, no live inbox
        self._schedule = None  # FrameSchedule: a file's frames applied at the ticks of their stamps (headless)
        self._schedule_i = 0
        self._iter = 0
        self._worker = None  # SkeletonWorker while the real-time loop runs
        self._publisher = None
        self.state_out = RobotStateBuffer(self.robot.n)  # the latest q, qd for 200 Hz readers
        self._scenario = None
        self.scenario_name = None
        self._build_human_model()
        self._home = self.robot.q_home_rad.copy()
        self._reset_state()
        self._factory = ControllerFactory(self.robot, self._home, self.limits)
        self._tick = None
        self._rebuild_controller()
        if self.config.scenario:
            self._load_scenario(self.config.scenario)
        self.running = self.config.autostart
        self._publish(None)

    # ------------------------------------------------------------------ construction helpers
    def _build_human_model(self):
        T = None if self.config.T_robot_camera is None else np.asarray(self.config.T_robot_camera, float)
        self.human = HumanModel(T_robot_camera=T, stale_after_s=self.config.stale_after_s)
        self._obstacles = ObstacleCapsules.empty()
        if getattr(self, "_worker", None) is not None:
            self._worker.human = self.human

    def _reset_state(self):
        self.k = 0
        self.q = self._home.copy()
        self.qd = np.zeros(self.robot.n)
        self.report_acc = ReportAccumulator(self.dt_s, self.limits.v_max_rad_s, self.limits.a_max_rad_s2)
        if getattr(self, "_closed_loop", None) is not None:
            self._closed_loop.report = self.report_acc
        self.task_phase_s = 0.0  # the task's phase: advances at the SSM speed scale (app.control.ssm)
        self._ssm_scale = 1.0
        self._frames_applied = 0
        self._last_frame_tick = None
        self._loop_stats = LoopStats()
        self._fault = None
        self._stale_braking = False
        self._last_res = None
        self._schedule_i = 0
        self._steps_left = 0
        self._steps_idle.set()

    def _rebuild_controller(self):
        self._tick = self._factory.tick_for(self.params)
        self._closed_loop = ClosedLoop(self._tick, self.dt_s, self.limits.q_min_rad, self.limits.q_max_rad, self.report_acc)

    def _load_scenario(self, name: str):
        from app.sim.scenarios import SCENARIOS

        if name not in SCENARIOS:
            raise ParamError("name", f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
        self._scenario = SCENARIOS[name](seed=self.config.seed, noise_m=self.config.noise_m, latency_s=self.config.latency_s)
        self.scenario_name = name
        self.simulated_person = True

    # ------------------------------------------------------------------ thread-safe interface
    def submit(self, fn, timeout_s: float = 2.0):
        """Run ``fn()`` on the loop thread between two ticks and return its result (or raise its
        error). Without a running loop thread it runs at once."""
        if self._thread is None or not self._thread.is_alive():
            with self._direct:  # no loop thread: commands from several threads still run one at a time
                result = fn()
                self._publish(self._last_res)
            return result
        done = threading.Event()
        box: dict = {}
        self._cmds.put((fn, done, box))
        if not done.wait(timeout_s):
            raise RiskspaceError("the control loop did not answer in time")
        if "error" in box:
            raise box["error"]
        return box.get("result")

    def set_params(self, changes: dict) -> dict:
        new = P.apply_changes(self.params, changes)  # validate in the caller: 4xx without touching the loop

        def apply():
            moving = [k for k in ARMED_REFUSED_PARAMS if k in changes and changes[k] != self.params.get(k)]
            if moving:
                self._refuse_if_armed(", ".join(moving))
            self.params = P.apply_changes(self.params, changes)
            self._rebuild_controller()
            self._record("/params", {"changes": changes})
            return dict(self.params)

        self.submit(apply)
        return new

    def run_action(self, action: str, steps: int | None = None) -> dict:
        if action not in ACTIONS:
            raise ParamError("action", f"must be one of {', '.join(ACTIONS)}, got {action!r}")
        if action == "step":
            if steps is None:
                steps = 1
            if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= MAX_STEPS:
                raise ParamError("steps", f"must be an integer in [1, {MAX_STEPS}], got {steps!r}")

        def apply():
            if action in ARMED_REFUSED_ACTIONS:
                self._refuse_if_armed(action)
            self._command(action, steps)
            return {"running": self.running, "tick": self.k, "stepping": self._steps_left}

        out = self.submit(apply)
        if action == "step" and out.get("stepping"):
            # the loop advances them a chunk per iteration and answers other commands in between;
            # this caller waits for its own steps (a pause or a reset ends them early)
            self._steps_idle.wait(STEP_WAIT_S)
            out = {"running": self.running, "tick": self.k, "stepping": self._steps_left}
        return out

    def load_scenario(self, name: str) -> dict:
        from app.sim.scenarios import SCENARIOS

        if not isinstance(name, str) or name not in SCENARIOS:
            raise ParamError("name", f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")

        def apply():
            self._refuse_if_armed(f"scenario {name}")
            self._command("scenario", name)
            return {"scenario": name}

        return self.submit(apply)

    def set_schedule(self, schedule) -> None:
        """Headless runs: apply ``schedule``'s frames at their ticks (app.runtime.schedule), so
        the run is a function of the file, never of the machine's load."""
        self._schedule, self._schedule_i = schedule, 0
        self.simulated_person = False

    def push_frame(self, frame, source: str = "api") -> None:
        """Called by sources (any thread): the frame is applied at the next tick."""
        self._inbox.put((frame, source))

    def snapshot(self) -> dict:
        return self._snapshot

    def robot_state(self) -> dict:
        """The newest (tick, t_s, q, qd, stale_braking), at any rate, without waiting on the loop."""
        return self.state_out.read()

    def sync_to(self, q_rad) -> dict:
        """Put the simulated arm at ``q_rad`` at rest (arming real drives: no jump). The joint
        vector must be finite and inside the limits."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (self.robot.n,) or not np.all(np.isfinite(q)):
            raise ParamError("q_rad", f"need {self.robot.n} finite joint angles, got {q_rad!r}")
        if np.any(q < self.robot.q_min_rad) or np.any(q > self.robot.q_max_rad):
            raise ParamError("q_rad", "outside the joint limits: move the arm inside its limits before arming")

        def apply():
            self._end_steps()  # steps run faster than real time: none survives the drives' sync
            self.q = q.copy()
            self.qd = np.zeros(self.robot.n)
            self._record("/commands", {"action": "sync", "arg": q.tolist()})
            self.state_out.write(self.k, self.k * self.dt_s, self.q, self.qd, self._stale_braking)
            return {"tick": self.k, "q": self.q.tolist()}

        return self.submit(apply)

    @property
    def armed(self) -> bool:
        """The drives' armed flag (raised by their arming path through ``state_out``)."""
        return self.state_out.armed

    def _refuse_if_armed(self, what: str) -> None:
        """On the loop thread, between two ticks: the arming's flag and its sync are ordered with
        every command, so nothing issued around the arming instant slips through."""
        if self.state_out.armed:
            raise RiskspaceError(f"{what}: {DISARM_FIRST}")

    def _end_steps(self) -> None:
        self._steps_left = 0
        self._steps_idle.set()

    @property
    def loop_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def report(self) -> dict:
        return self.report_acc.report(self.rejects.total)

    def last_tick_summary(self) -> tuple[float, float, float, float] | None:
        """``(min obstacle distance [m], min self distance [m], ||r_+||, tracking error [m])`` of
        the newest tick (None before the first, or while braking on stale tracking). Headless
        readers (evaluate) sample it between ``run_ticks`` calls."""
        return None if self._last_res is None else self._last_res.summary()

    # recording
    def start_recording(self, path) -> dict:
        def apply():
            if self._recorder is not None and self._recorder.active:
                raise RiskspaceError(f"already recording to {self._recorder.path}")
            try:
                rec = Recorder(path)
            except OSError as exc:
                raise RiskspaceError(f"cannot record to {path}: {exc}") from exc
            self._recorder = rec
            rec.put("/meta", self.k, self.k * self.dt_s, self._meta())
            # start the person's filter fresh (its history is not in the file), and re-apply the
            # newest frame at once so the person never vanishes from the controller's view
            self._build_human_model()
            self._record("/commands", {"action": "human_reset", "arg": None})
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

    # ------------------------------------------------------------------ loop
    def warmup(self) -> None:
        """Compile (or load from numba's cache) every kernel the loop uses, before real time
        starts: a first compile takes seconds and must not happen inside a 1 ms tick. Pure: no
        state changes."""
        if self._last_res is not None:  # the probes reuse the tick's workspace: keep the newest result's numbers
            self._last_res.detach()
        probe = ObstacleCapsules.spheres([[2.0, 0.0, 1.0]], 0.05)
        for obstacles in (self._obstacles, probe):
            res = self._tick(self.q, self.qd, obstacles, self.k * self.dt_s, self.dt_s)
            integrate(self.q, self.qd, res.qdd_rad_s2, self.dt_s, self.robot.q_min_rad, self.robot.q_max_rad)
            res.summary()
            _ = res.out, res.risk
        self.robot.kinematics(self.q, self.qd)

    def start(self):
        if self._thread is not None:
            return
        self.warmup()
        self._stop.clear()
        if self.config.realtime:
            self._worker = SkeletonWorker(self.human, self._inbox, self.rejects, lambda: self.k * self.dt_s)
            self._worker.start()
            self._publisher = Publisher(self._publish)
            self._publisher.start()
        self._thread = threading.Thread(target=self._loop, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        for helper in (self._worker, self._publisher):
            if helper is not None:
                helper.stop()
        self._worker = self._publisher = None
        if self._recorder is not None:
            self.stop_recording()

    def run_ticks(self, n: int, progress=None):
        """Headless: run n ticks now, as fast as possible (record, replay, tests)."""
        for _ in range(n):
            self._drain_commands()
            self._step()
            if progress is not None:
                progress.update(1)

    def _loop(self):
        if self.config.realtime:
            self.timer_slack = tighten_timer_slack()  # this thread's sleeps end on time (app.runtime.rt)
        period = self.dt_s
        next_t = time.perf_counter()
        while not self._stop.is_set():
            t0 = time.perf_counter()
            self._drain_commands()
            self._step()
            t1 = time.perf_counter()
            if self.config.realtime:
                self._loop_stats.add(t0 - next_t, t1 - t0, period)
                next_t += period
                delay = next_t - time.perf_counter()
                if delay > 0:
                    sleep_until(next_t)
                elif delay < -0.05:  # far behind (debugger, suspend): resynchronise, count it
                    next_t = time.perf_counter()
            else:
                self._loop_stats.add(0.0, t1 - t0, period)

    def _drain_commands(self):
        if self._cmds.empty():  # the usual tick: no command, no exception raised and caught
            return
        while True:
            try:
                fn, done, box = self._cmds.get_nowait()
            except queue.Empty:
                return
            try:
                box["result"] = fn()
                self._publish(self._last_res)  # callers read their change back at once
            except Exception as exc:  # noqa: BLE001  (handed back to the caller's thread)
                box["error"] = exc
            done.set()

    def _command(self, action, arg):
        """Run-state commands (recorded: they change the trajectory)."""
        if action == "start":
            self.running = True
        elif action == "pause":
            self.running = False
            self._steps_left = 0
            self._steps_idle.set()
        elif action == "reset":
            self._reset_state()
            self.running = False
        elif action == "step":
            self.running = False
            self._record("/commands", {"action": action, "arg": arg})
            if self.loop_alive:  # the loop advances them a chunk per iteration, answering commands between
                self._steps_left = int(arg)
                self._steps_idle.clear()
            else:
                for _ in range(int(arg)):
                    self._advance()
            return
        elif action == "scenario":
            self._load_scenario(arg)
            self._reset_state()
            self._build_human_model()
        self._record("/commands", {"action": action, "arg": arg})

    def _step(self):
        self._iter += 1
        if self.running:
            self._advance()
        elif self._steps_left > 0:
            if self.state_out.armed:  # armed mid-way: the remaining steps are dropped
                self._end_steps()
                return
            n = min(self._steps_left, STEP_CHUNK)
            self._steps_left -= n
            for _ in range(n):
                self._advance()
            if self._steps_left == 0:
                self._publish(self._last_res)  # the caller reads its steps back at once
                self._steps_idle.set()
        else:  # paused: the arm holds still; say so to 200 Hz readers (the drives' watchdog) and the UI
            self.state_out.write(self.k, self.k * self.dt_s, self.q, self.qd, self._stale_braking)
            if self._iter % max(1, int(round(1.0 / (SNAPSHOT_HZ * self.dt_s)))) == 0:
                self._publish(self._last_res)

    def _advance(self):
        """One control tick at t = k dt."""
        k, dt = self.k, self.dt_s
        t = k * dt
        self._take_frames(t)
        obstacles = self._obstacles
        live_stale = not self.simulated_person and self._is_stale(k)  # simulated people are never stale
        self._stale_braking = live_stale
        st = self._closed_loop.step(self.q, self.qd, obstacles, self.task_phase_s, self._ssm_scale, braking=live_stale)
        self.q, self.qd, self.task_phase_s, self._ssm_scale = st.q, st.qd, st.phase_s, st.speed_scale
        res = st.res
        self.k = k + 1
        self._last_res = res
        self.state_out.write(self.k, self.k * dt, self.q, self.qd, self._stale_braking)
        if self._worker is not None and self._scenario is not None and k % self._sim_period == 0:
            # after the tick, not before: the worker's 30 Hz human model then runs while the loop
            # sleeps instead of delaying this tick (measured with riskspace bench --loop)
            self._worker.request_sim(self._scenario, t, self._robot_points())
        if self._recorder is not None and k % max(1, int(round(1.0 / (STATE_RECORD_HZ * dt)))) == 0:
            self._record("/state", {"q": self.q.tolist(), "qd": self.qd.tolist(), "region": res.region if res else "S_o"})
        if k % max(1, int(round(1.0 / (SNAPSHOT_HZ * dt)))) == 0:
            self._request_publish(res)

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

    # ------------------------------------------------------------------ snapshot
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


__all__ = ["Engine", "EngineConfig", "ACTIONS", "ARMED_REFUSED_ACTIONS", "ARMED_REFUSED_PARAMS", "REGIONS"]
