"""The engine: the control loop — its commands and run state — composed of single-concept parts:

    skeleton frames (sources' threads, or the simulated scenario) ──▶ inbox ──▶ SkeletonWorker
    inbox + commands ──(between ticks)──▶ human model ──▶ ClosedLoop (app.sim.closed_loop: tick,
        bounded command, integrator, report) ──▶ RobotStateBuffer, recorder queue, Publisher

* app.runtime.engine_config — :class:`EngineConfig` (re-exported here);
* app.runtime.frame_intake — how skeleton frames reach the loop (a part of the Engine);
* app.runtime.engine_recording — recording commands; app.runtime.engine_snapshot — the snapshot;
* app.runtime.drives_link — what the drives use: the robot state, the bumpless sync, the armed flag;
* app.runtime.controllers — the tick built from the parameters (rebuilt only where they changed);
* app.sim.closed_loop — the pure step (shared with the paper's simulations);
* app.runtime.state_buffer — the newest q, q̇ for the drives (a seqlock, shared memory live), and
  the drives' armed flag: while it is up the loop refuses reset, step, scenario, task and
  controller, between two ticks, so nothing slips through around the arming instant;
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

import gc
import queue
import threading
import time

import numpy as np

from app.control.limits import JointLimits
from app.control.regions import REGIONS
from app.errors import ParamError, RiskspaceError
from app.geometry.capsules import ObstacleCapsules
from app.robot.model import RobotModel
from app.runtime import params as P
from app.runtime.controllers import ControllerFactory
from app.runtime.drives_link import DrivesLink
from app.runtime.engine_config import EngineConfig
from app.runtime.engine_recording import RecordingControl
from app.runtime.engine_snapshot import SnapshotSource
from app.runtime.frame_intake import FrameIntake
from app.runtime.loop_stats import LoopStats, sleep_until
from app.runtime.publisher import SNAPSHOT_HZ, Publisher
from app.runtime.recording import Recorder
from app.runtime.rt import tighten_timer_slack
from app.runtime.state_buffer import RobotStateBuffer
from app.runtime.workers import SkeletonWorker
from app.sim.closed_loop import ClosedLoop
from app.sim.integrator import integrate
from app.sim.report import ReportAccumulator
from app.skeleton.format import RejectCounter

STATE_RECORD_HZ = 100.0
SKELETON_HZ = 30.0
ACTIONS = ("start", "pause", "reset", "step")
MAX_STEPS = 10_000  # per "step" command (the API answers 422 beyond)
STEP_CHUNK = 50  # ticks advanced per loop iteration while stepping: the loop keeps answering commands
STEP_WAIT_S = 60.0  # a step call waits at most this long for its ticks (10 000 take ~0.2 s live)
#: refused while the drives are armed (they would move the real arm hard): these actions, a
#: scenario, and a change of these parameters
ARMED_REFUSED_ACTIONS = ("reset", "step")
ARMED_REFUSED_PARAMS = P.ARMED_REFUSED_PARAMS
DISARM_FIRST = "the drives are armed: disarm first (it would move the real arm)"


class Engine(FrameIntake, RecordingControl, SnapshotSource, DrivesLink):
    """The loop and its commands: run state (running, stepping, reset, scenario), parameters, the
    armed guard, ticks live or headless. How frames come in, recording, the snapshot and the
    drives' side (robot state, sync, the armed flag) are its parts' (app.runtime.frame_intake,
    engine_recording, engine_snapshot, drives_link)."""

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
        self._snapshot = None  # app.runtime.contracts.Snapshot (the first one is published below)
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

    def _state_jumped(self) -> None:
        """The arm's state was set, not integrated (reset, scenario, the drives' sync, a recording's
        first tick; live and in replay alike): a controller that holds its command between solves
        (cbf) solves afresh on the next tick instead of applying a command solved for another pose."""
        tick = getattr(self, "_tick", None)  # None while __init__ first sets the state
        restart = getattr(tick.controller, "restart_hold", None) if tick is not None else None
        if restart is not None:
            restart()

    def _reset_state(self):
        self._state_jumped()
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
        """The run's report (app.sim.report); with ``cbf_infeasible_ticks`` (ticks the cbf filter's
        QP answered with its "get no closer" relaxation, since the controller was last built) when
        the controller is cbf."""
        rep = self.report_acc.report(self.rejects.total)
        relaxed = getattr(self._tick.controller, "infeasible_ticks", None)
        if relaxed is not None:
            rep["cbf_infeasible_ticks"] = int(relaxed)
        return rep

    def last_tick_summary(self) -> tuple[float, float, float, float] | None:
        """``(min obstacle distance [m], min self distance [m], ||r_+||, tracking error [m])`` of
        the newest tick (None before the first, or while braking on stale tracking). Headless
        readers (evaluate) sample it between ``run_ticks`` calls."""
        return None if self._last_res is None else self._last_res.summary()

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
            # everything alive now (modules, numba, pinocchio, the engine: ~130k objects) leaves
            # the collector's view: a full collection over them took 130-150 ms here (loaded VM): a stalled loop
            gc.collect()
            gc.freeze()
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
        q0, qd0 = self.q, self.qd  # the pose this tick's result (pairs, tool, region) is of
        st = self._closed_loop.step(q0, qd0, obstacles, self.task_phase_s, self._ssm_scale, braking=live_stale)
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
            self._request_publish(res, k, q0, qd0)  # one pose: the result and the q it was computed at


__all__ = ["ACTIONS", "ARMED_REFUSED_ACTIONS", "ARMED_REFUSED_PARAMS", "REGIONS", "Engine", "EngineConfig"]
