"""DriveStreamer: the guarded 200 Hz stream of joint position commands to the MCDC drives.

The engine's simulated arm is the setpoint generator (paper §4: "sent position command (derived
by numerical integration) to the position controller (MCDC 3006 S) via RS-232 every 5 ms"). The
streamer reads it through three calls only, so an in-process :class:`~app.runtime.engine.Engine`
and the :class:`~app.runtime.process.EngineProcess` proxy both work:

* ``engine.robot_state()`` -> ``{"tick", "t_s", "q", "qd", "stale_braking", "seq"}`` (any rate);
* ``engine.sync_to(q_rad)`` -> puts the simulated arm at rest at ``q`` (ParamError outside limits);
* nothing else (``snapshot()`` is not needed).

What it does is a loop and its schedule, in one thread, every period (5 ms): **read** the
engine's ``q`` (and ask the engine-side :mod:`~app.drives.interlocks`), **limit** it
(:func:`bounded_step`: clipped to the drive's limits, moved from the previous command by at most
``max_speed_rad_s x dt``, ``dt`` the engine time since the previous sample, one to four periods;
a jump becomes a ramp at the speed limit; cuts are counted in ``status()["clipped_steps"]``),
**write** it (:meth:`McdcHardware.write <app.drives.hardware.McdcHardware.write>`: ``LA`` + ``M``
on every port in lock step, the read-backs checked as they arrive). A cycle more than a period
late restarts the schedule instead of bursting.

Around the loop: :meth:`DriveStreamer.arm` is the hardware's ``on_activate`` (checks, the
bumpless ``engine.sync_to``, limits, ``EN``); every stop (:meth:`disarm`, :meth:`estop`,
:meth:`shutdown`, also registered with atexit, an interlock, an internal error) ends the loop
and runs its ``on_deactivate``, the safe stop of every axis at once (:mod:`~app.drives.safe_stop`).
Each stop is recorded with its cause, the time it was decided and a timeline; nothing re-arms by
itself.
"""

from __future__ import annotations

import atexit
import threading
import time
import weakref
from collections import deque
from dataclasses import asdict
from pathlib import Path

import numpy as np

from app.drives import interlocks
from app.drives.bandwidth import check_bandwidth
from app.drives.config import DrivesConfig
from app.drives.hardware import DriveArmError, McdcHardware
from app.drives.interlocks import StopCause
from app.drives.safe_stop import stop_time

CLIP_TOL_RAD = 1e-9  # a step or position cut by less is round-off, not a clip
MAX_STEP_PERIODS = 4  # a step may cover the engine's motion of at most this many periods (a late stream)


def bounded_step(q, q_prev, lo, hi, v_max, dt_s):
    """The streamer's command limit: ``q`` clipped into ``[lo, hi]``, then the step from
    ``q_prev`` cut to ``v_max dt``. Returns ``(q_new, cut, pos_cut)`` with the per-joint flags
    of a speed cut and a position cut (beyond :data:`CLIP_TOL_RAD`). The engine commands
    inside the same limits, so both flags stay False (tests/test_drives_clip.py)."""
    step_max = v_max * dt_s
    q_lim = np.clip(q, lo, hi)
    want = q_lim - q_prev
    cut = np.abs(want) > step_max + CLIP_TOL_RAD
    pos_cut = np.abs(q_lim - q) > CLIP_TOL_RAD
    return q_prev + np.clip(want, -step_max, step_max), cut, pos_cut


def _shutdown_at_exit(ref):
    s = ref()
    if s is not None:
        try:
            s.shutdown("process exiting (atexit)")
        except Exception:  # noqa: BLE001 - nothing to report to at exit
            pass


def _thread_priority() -> str:
    """SCHED_FIFO for the calling thread only (Linux applies sched_setscheduler(0) per thread),
    so the OS runs the stream before busy neighbours; else what the process already has."""
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return "SCHED_FIFO"
    except (AttributeError, OSError, PermissionError):
        return "normal"


def _now_iso() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t)) + f".{int(t % 1 * 1000):03d}"


class DriveStreamer:
    """Arms, streams to and stops the MCDC drives of ``config`` for ``engine``."""

    def __init__(self, config: DrivesConfig | None, engine, clock=time.monotonic, *, port_opener=None):
        self.config = config
        self.engine = engine
        self._clock = clock
        self.bandwidth = None
        if config is not None:
            self.bandwidth = check_bandwidth(config)
            self.bandwidth.raise_if_failing(config, config.source)
        self._lock = threading.RLock()  # arm / stop transitions
        self._pub = threading.Lock()  # published fields below
        self.hw = McdcHardware(config, clock, port_opener, self._pub)
        self._state = "disarmed"
        self._thread: threading.Thread | None = None
        self._stop_request: StopCause | None = None
        self._periods = deque(maxlen=2000)
        self._late = deque(maxlen=2000)
        self._cycles = 0
        self._overruns = 0
        self._clipped_steps = 0
        self._pos_clipped_steps = 0
        self._armed_since: str | None = None
        self._last_stop: dict | None = None
        self._stops: deque = deque(maxlen=20)
        self._last_error: dict | None = None
        self._last_cycle_t: float | None = None
        self._priority: str | None = None
        self._shutting_down = False
        atexit.register(_shutdown_at_exit, weakref.ref(self))

    @classmethod
    def from_file(cls, path, engine, clock=time.monotonic) -> "DriveStreamer":
        """Load and check the drives file (ConfigError / ParamError name the problem; a wiring
        that cannot hold the rate is refused here, at startup)."""
        return cls(DrivesConfig.load(Path(path)), engine, clock)

    # ------------------------------------------------------------------------------ public API
    @property
    def armed(self) -> bool:
        return self._state == "armed"

    @property
    def clipped_steps(self) -> int:
        """Cycles since the last arm() in which a joint's step had to be cut to its speed limit
        (also ``status()["clipped_steps"]``; 0 when the engine stays inside the limits)."""
        return self._clipped_steps

    def arm(self) -> dict:
        """Check every drive, sync the simulated arm to the measured one, load the limits,
        enable, stream. Raises :class:`DriveArmError` (a RiskspaceError) when refused."""
        if self.config is None:
            raise DriveArmError("no drives configured: start the server with --drives FILE.toml")
        with self._lock:
            if self._state == "shut down" or self._shutting_down:
                raise DriveArmError("the drives are shut down (the process is exiting)")
            if self._state in ("armed", "arming", "stopping"):
                raise DriveArmError(f"already {self._state}: disarm first")
            self._state = "arming"
            try:
                self.hw.on_activate(self.engine)
                self._reset_stream_stats()
            except Exception as exc:  # noqa: BLE001 - every failure refuses the arming, drives left safe
                self._abort_arm(exc)
                if isinstance(exc, DriveArmError):
                    raise
                raise DriveArmError(f"arming refused: {exc}") from exc
            self._stop_request = None
            self._state = "armed"
            self._armed_since = _now_iso()
            self._thread = threading.Thread(target=self._run, name="mcdc-streamer", daemon=True)
            self._thread.start()
        return self.status()

    def disarm(self) -> dict:
        """Stop streaming; V0, wait for rest, DI (where configured). No-op when not armed."""
        return self._request_stop(StopCause("disarm", "disarm requested"))

    def estop(self) -> dict:
        """Like :meth:`disarm`, recorded as an emergency stop. When not armed it still sends V0
        (and DI where configured) to every drive it can reach."""
        return self._request_stop(StopCause("estop", "emergency stop requested"), always=True)

    def shutdown(self, reason: str = "process exiting") -> dict:
        """Stop as :meth:`disarm` and refuse any further arming (server exit, signals, atexit).
        Idempotent; an arming in progress completes first and is then stopped."""
        with self._lock:  # waits for an arm() in progress; no arm() starts after this
            self._shutting_down = True
        st = self._request_stop(StopCause("shutdown", reason))
        with self._lock:
            self._state = "shut down"
        return {**st, "state": "shut down", "armed": False}

    def _reset_stream_stats(self):
        with self._pub:
            self._periods.clear()
            self._late.clear()
            self._cycles = self._overruns = 0
            self._clipped_steps = self._pos_clipped_steps = 0
            self._last_cycle_t = None

    def _abort_arm(self, exc: BaseException):
        self._last_error = {"kind": "arm_refused", "message": str(exc), "time": _now_iso(), "t": self._clock()}
        report = self.hw.on_deactivate(StopCause("arm_refused", str(exc)), [])
        self._last_error["stop_report"] = report
        self.hw.close()
        self._state = "disarmed"

    # ------------------------------------------------------------------------------ the loop
    def _run(self):
        self._priority = _thread_priority() if self.config.stream.realtime else "normal"
        try:
            cause = self._stream()
        except Exception as exc:  # noqa: BLE001
            cause = StopCause("internal_error", f"streamer failed: {exc!r}")
        self._finish(cause)

    def _stream(self) -> StopCause:
        """read -> limit -> write, every period, until a stop is requested or an interlock trips."""
        s, hw = self.config.stream, self.hw
        period, clock = s.period_s, self._clock
        last_key, last_alive, stale_since = None, clock(), None
        t_next = clock()
        prev_start = None
        lo = np.array([a.cfg.min_rad for a in hw.axes])
        hi = np.array([a.cfg.max_rad for a in hw.axes])
        v_max = np.array([a.cfg.max_speed_rad_s for a in hw.axes])
        idx = np.array([a.cfg.joint_index for a in hw.axes])
        t_engine_prev = None
        while True:
            req = self._stop_request
            if req is not None:
                return req
            # read
            now = clock()
            try:
                st = self.engine.robot_state()
            except Exception as exc:  # noqa: BLE001
                return interlocks.engine_failed(exc)
            key = (st["tick"], st.get("seq"))
            if key != last_key:
                last_key, last_alive = key, now
            if st["stale_braking"]:
                stale_since = now if stale_since is None else stale_since
            else:
                stale_since = None
            q = np.asarray(st["q"], dtype=float)[idx]
            cause = (interlocks.loop_stall(st["tick"], now - last_alive, s.loop_watchdog_s)
                     or interlocks.skeleton_stale(None if stale_since is None else now - stale_since, s.stale_grace_s)
                     or interlocks.bad_command(q))
            if cause is not None:
                return cause
            # limit: the step may cover what the engine can move in the engine time since the last
            # sample (at least one period, at most MAX_STEP_PERIODS): an engine inside its speed
            # limit is never cut, however late this thread samples it
            t_engine = st.get("t_s")
            dt = period
            if t_engine is not None and t_engine_prev is not None and t_engine > t_engine_prev:
                dt = min(max(t_engine - t_engine_prev, period), MAX_STEP_PERIODS * period)
            t_engine_prev = t_engine
            q_new, cut, pos_cut = bounded_step(q, hw.read().commanded, lo, hi, v_max, dt)
            with self._pub:
                for a, c, pc in zip(hw.axes, cut, pos_cut):
                    a.clipped += int(c)
                    a.pos_clipped += int(pc)
                self._clipped_steps += int(cut.any())
                self._pos_clipped_steps += int(pos_cut.any())
            # write
            start = clock()
            cause = hw.write(q_new)
            with self._pub:
                if prev_start is not None:
                    self._periods.append(start - prev_start)
                self._late.append(start - t_next)
                self._cycles += 1
                self._last_cycle_t = start
            prev_start = start
            if cause is not None:
                return cause
            # schedule
            t_next += period
            now = clock()
            if now > t_next + period:  # more than a period behind: do not burst, restart the schedule
                with self._pub:
                    self._overruns += 1
                t_next = now
            wait = t_next - clock()
            if wait > 0:
                time.sleep(min(wait, period))

    # ------------------------------------------------------------------------------ stopping
    def _request_stop(self, cause: StopCause, always: bool = False) -> dict:
        if self.config is None:
            return self.status()
        with self._lock:
            t = self._thread
            running = t is not None and t.is_alive()  # armed, or already stopping on an interlock
            if running and self._state == "armed":
                self._stop_request = cause
        if running:
            t.join(stop_time(self.config) + 2.0)
            if t.is_alive():
                with self._pub:
                    self._last_error = {"kind": "stop_incomplete", "message": f"{cause.kind}: the stream thread did not finish",
                                        "time": _now_iso(), "t": self._clock()}
            return self.status()
        if always:  # not streaming: still tell every reachable drive to stop
            with self._lock:
                if self._state not in ("stopping", "arming"):
                    self.hw.open_for_stop()
                    t_decided, timeline = self._clock(), []
                    report = self.hw.on_deactivate(StopCause(cause.kind, cause.message + " (not armed)"), timeline)
                    self.hw.close()
                    self._record_stop(StopCause(cause.kind, cause.message + " (not armed)"), report, t_decided, timeline)
        return self.status()


    def _finish(self, cause: StopCause):
        t_decided = self._clock()
        self._state = "stopping"
        timeline: list = []
        report = self.hw.on_deactivate(cause, timeline)
        self.hw.close()
        self._record_stop(cause, report, t_decided, timeline)
        with self._lock:
            if self._state == "stopping":
                self._state = "disarmed"
            self._thread = None if self._thread is threading.current_thread() else self._thread

    def _record_stop(self, cause: StopCause, report: dict, t_decided: float | None = None, timeline: list | None = None):
        entry = {**asdict(cause), "time": _now_iso(), "t": self._clock(), "t_decided": t_decided, "stop_report": report,
                 "timeline": timeline or []}
        with self._pub:
            self._last_stop = entry
            self._stops.append({k: v for k, v in entry.items() if k != "timeline"})  # the timeline: last stop only
            self._armed_since = None

    # ------------------------------------------------------------------------------ status
    def status(self) -> dict:
        """Everything about the drives, JSON-able (no I/O: values as last measured)."""
        if self.config is None:
            return {"configured": False, "armed": False, "state": "not configured (serve --drives FILE.toml)"}
        cfg, s = self.config, self.config.stream
        with self._pub:
            periods = np.array(self._periods, dtype=float)
            late = np.array(self._late, dtype=float)
            joints = self.hw.joint_status()
            totals = {k: sum((j["commands_sent"] or {}).get(k, 0) for j in joints) for k in ("LA", "M", "POS", "OST")}
            lines = {ln.port: ln for ln in self.hw.lines}
            ports = []
            for p in self.bandwidth.ports:
                ln = lines.get(p.port)
                entry = {"port": p.port, "baud": p.baud, "joints": list(p.joints),
                         "open": bool(ln is not None and self._state in ("armed", "stopping", "arming")), "budget": p.as_dict()}
                if ln is not None:
                    entry.update(ln.line.stats())
                ports.append(entry)
            last_cycle_age = None if self._last_cycle_t is None else self._clock() - self._last_cycle_t
            out = {
                "configured": True,
                "armed": self._state == "armed",
                "state": self._state,
                "file": cfg.source,
                "answer_mode": s.answer_mode,
                "pattern": ("LA<counts> + M per drive, each confirmed 'OK' (ANSW2, request/response per line)" if s.answer_mode == 2
                            else "LA<counts> per drive (ANSW1, unconfirmed) + one M per line (broadcast when shared)"),
                "rate_hz": s.rate_hz,
                "period_ms": s.period_s * 1e3,
                "armed_since": self._armed_since,
                "ports": ports,
                "joints": joints,
                "unconfigured_joints": [n for n in (cfg.joints.names if cfg.joints else ()) if n not in {d.joint for d in cfg.drives}],
                "last_stop": self._last_stop,
                "stops": list(self._stops),
                "last_error": self._last_error,
                "notes": list(self.hw.notes),
                "thread_priority": self._priority,
                "cycles": self._cycles,
                "overruns": self._overruns,
                "clipped_steps": self._clipped_steps,
                "position_clipped_steps": self._pos_clipped_steps,
                "last_cycle_age_s": last_cycle_age,
                "period": _stats_ms(periods),
                "jitter": _stats_ms(np.abs(late)),
                "commands_sent": {**totals, "total": sum(totals.values())},
                "interlocks": {"loop_watchdog_ms": s.loop_watchdog_s * 1e3, "stale_grace_s": s.stale_grace_s,
                               "answer_timeout_ms": s.answer_timeout_s * 1e3, "following_error": "per joint, max_following_error_rad",
                               "readback_hz": s.readback_hz},
                "bandwidth": self.bandwidth.as_dict(),
            }
        return out


def _stats_ms(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"samples": 0, "mean_ms": None, "p50_ms": None, "p99_ms": None, "max_ms": None, "min_ms": None}
    x = x * 1e3
    return {"samples": int(x.size), "mean_ms": float(x.mean()), "p50_ms": float(np.percentile(x, 50)),
            "p99_ms": float(np.percentile(x, 99)), "max_ms": float(x.max()), "min_ms": float(x.min())}


__all__ = ["DriveArmError", "DriveStreamer", "StopCause"]
