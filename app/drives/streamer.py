"""DriveStreamer: the guarded 200 Hz stream of joint position commands to the MCDC drives.

The engine's simulated arm is the setpoint generator (paper §4: "sent position command (derived
by numerical integration) to the position controller (MCDC 3006 S) via RS-232 every 5 ms"). The
streamer reads it through three calls only, so an in-process :class:`~app.runtime.engine.Engine`
and the :class:`~app.runtime.process.EngineProcess` proxy both work:

* ``engine.robot_state()`` -> ``{"tick", "t_s", "q", "qd", "stale_braking", "seq"}`` (any rate);
* ``engine.sync_to(q_rad)`` -> puts the simulated arm at rest at ``q`` (ParamError outside limits);
* nothing else (``snapshot()`` is not needed).

**Arming** (:meth:`DriveStreamer.arm`), phase by phase over all drives: open every port; set the
answer mode and check every drive answers (``ANSW``, ``GNODEADR`` = its node); refuse a drive
whose ``OST`` shows a fault; read every position (``POS``) and refuse one outside its limits;
check the control loop is advancing; ``engine.sync_to(measured)`` so the simulated arm starts
where the real one is (no jump); load and read back the limits (``LL`` lower/upper, ``APL1``,
``SP``, ``AC``, ``DEC``, ``LPC``, ``LCC``); load the measured position as target (``LA``); ``EN``
last; start streaming.

**Streaming**, one thread, every period (5 ms): each joint's ``q`` from ``robot_state()``, clipped
to the drive's limits, moved from the previous command by at most ``max_speed_rad_s x dt`` (``dt``
the engine time since the previous sample, one to four periods; a jump becomes a ramp at the
speed limit; cuts are counted in ``status()["clipped_steps"]``), converted to counts and sent as ``LA<counts>`` +
``M`` (``answer_mode = 2``: both confirmed "OK", request/response per line; ``answer_mode = 1``:
silent ``LA`` per drive and one ``M`` per line, a broadcast when the line is shared). All ports
are driven in lock step (each "round" sends one command on every port, then collects the
answers), so the axes get their setpoints together. Measured positions are read back round
robin (``readback_hz`` per drive, every tenth read an ``OST``) and checked against the
following-error limit.

**Stopping** (:meth:`disarm`, :meth:`estop`, and every interlock): streaming stops and every axis
gets ``V0`` at once - one non-blocking write per port, every port before any answer is read, so
a silent drive or a dead port delays no other axis (it decelerates with its own DEC); the
confirmations of all ports are then read together, the streamer waits until ``GN`` reads ~0 (or
the stopping time has passed), then ``DI`` where ``disable_on_stop``, again on all ports at once.
Interlocks: the control loop stalling (``tick``/``seq`` not advancing for ``loop_watchdog_ms``), a
drive not answering within ``answer_timeout_ms`` (on the streamer's clock) or answering an error,
noise on a line, a following error past its limit, a drive fault bit, the port vanishing
(OSError), the skeleton stale (``stale_braking``) for longer than ``stale_grace_s``, the process
exiting (:meth:`shutdown`, also registered with atexit), and an internal error. Each stop is
recorded with its cause, the time it was decided and a timeline; nothing re-arms by itself.
"""

from __future__ import annotations

import atexit
import select
import threading
import time
import weakref
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from app.drives.bandwidth import check_bandwidth
from app.drives.config import DriveConfig, DrivesConfig
from app.drives.protocol import (ASYNC_ANSWERS, OK, AnswerMode, DriveError, DriveTimeout, McdcDrive, McdcLine,
                                 OperationStatus, PortLost, format_command, open_port)
from app.errors import ParamError, RiskspaceError

OST_EVERY = 10  # every tenth read-back of a drive is its status register
ARM_TIMEOUT_S = 0.2  # answers during arming (settings, EEPROM reads) may be slower than streaming ones
STOP_TIMEOUT_S = 0.05  # confirmations of the stop's V0 / DI (they delay nothing: every port already has its V0)
CLIP_TOL_RAD = 1e-9  # a step or position cut by less is round-off, not a clip
MAX_STEP_PERIODS = 4  # a step may cover the engine's motion of at most this many periods (a late stream)
SENT_UNCONFIRMED = "sent (answer mode 1: not confirmed)"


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


class DriveArmError(RiskspaceError):
    """Arming was refused; the message names the joint / port and the reason."""


@dataclass(frozen=True)
class StopCause:
    kind: str  # disarm | estop | shutdown | loop_stall | skeleton_stale | drive_timeout | drive_error | drive_fault
    #            | line_noise | following_error | port_lost | engine_error | internal_error
    message: str
    joint: str | None = None
    port: str | None = None


@dataclass(eq=False)
class _Axis:
    cfg: DriveConfig
    drive: McdcDrive
    q_cmd: float = 0.0
    counts_cmd: int = 0
    q_meas: float | None = None
    counts_meas: int | None = None
    meas_t: float | None = None
    ferr: float | None = None
    status: OperationStatus | None = None
    reads: int = 0
    sent: dict | None = None
    clipped: int = 0  # cycles whose step was cut to the speed limit
    pos_clipped: int = 0  # cycles whose command was cut to [min_rad, max_rad]

    def __post_init__(self):
        self.sent = {"LA": 0, "M": 0, "POS": 0, "OST": 0}


@dataclass(eq=False)
class _Line:
    port: str
    serial: object
    line: McdcLine
    axes: list
    read_acc: float = 0.0
    read_next: int = 0
    outstanding: int = 0  # answers due from the last cycle and not read (a cycle cut short by a fault)
    noise_seen: int = 0  # line.noise_bytes when last checked

    @property
    def shared(self) -> bool:
        return len(self.axes) > 1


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
        self._open = port_opener or self._open_port
        self.bandwidth = None
        if config is not None:
            self.bandwidth = check_bandwidth(config)
            self.bandwidth.raise_if_failing(config, config.source)
        self._lock = threading.RLock()  # arm / stop transitions
        self._pub = threading.Lock()  # published fields below
        self._state = "disarmed"
        self._thread: threading.Thread | None = None
        self._stop_request: StopCause | None = None
        self._lines: list[_Line] = []
        self._axes: list[_Axis] = []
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
        self._notes: list[str] = []
        self._priority: str | None = None
        self._shutting_down = False
        atexit.register(_shutdown_at_exit, weakref.ref(self))

    @classmethod
    def from_file(cls, path, engine, clock=time.monotonic) -> "DriveStreamer":
        """Load and check the drives file (ConfigError / ParamError name the problem; a wiring
        that cannot hold the rate is refused here, at startup)."""
        return cls(DrivesConfig.load(Path(path)), engine, clock)

    def _open_port(self, port: str, baud: int):
        return open_port(port, baud, xonxoff=self.config.stream.xonxoff)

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
                self._arm_sequence()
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

    # ------------------------------------------------------------------------------ arming
    def _arm_sequence(self):
        cfg, s = self.config, self.config.stream
        self._notes = []
        st0, t0 = self._robot_state(), self._clock()
        # 1. ports
        self._lines, self._axes = [], []
        for port, drives in cfg.ports.items():
            try:
                ser = self._open(port, drives[0].baud)
            except Exception as exc:  # noqa: BLE001
                raise DriveArmError(f"cannot open {port} for {', '.join(d.joint for d in drives)}: {exc}") from exc
            line = McdcLine(ser, name=port, clock=self._clock)
            axes = [_Axis(d, McdcDrive(line, d.node, max(ARM_TIMEOUT_S, s.answer_timeout_s), s.answer_mode, name=d.joint))
                    for d in drives]
            self._lines.append(_Line(port, ser, line, axes))
            self._axes.extend(axes)
        # 2. every drive answers, with its node number
        for ax in self._axes:
            try:
                addr = ax.drive.connect(s.answer_mode)
            except DriveTimeout as exc:
                raise DriveArmError(f"{ax.cfg.label} does not answer: check power, cable, baud ({ax.cfg.baud}) and node number ({exc})") from exc
            except DriveError as exc:
                raise DriveArmError(f"{ax.cfg.label} refused the answer mode: {exc}") from exc
            if ax.cfg.node is not None and addr != ax.cfg.node:
                raise DriveArmError(f"{ax.cfg.label}: the drive answering reports node {addr}, not {ax.cfg.node}")
        # 3. no fault
        for ax in self._axes:
            ax.status = ax.drive.status()
            if ax.status.faults:
                raise DriveArmError(f"{ax.cfg.label} reports {', '.join(ax.status.faults)} (OST {ax.status.raw}): clear the fault before arming")
            try:
                enc = ax.drive.encoder_resolution()
                if abs(enc - ax.cfg.encres) > 0.5:
                    raise DriveArmError(f"{ax.cfg.label}: the drive's ENCRES is {enc}, the drives file says {ax.cfg.encres:g}")
            except DriveArmError:
                raise
            except (DriveTimeout, PortLost):
                raise
            except DriveError:
                self._notes.append(f"{ax.cfg.joint}: ENCRES not verified (GENCRES not answered)")
        # 4. measured positions, inside the limits
        for ax in self._axes:
            c = ax.drive.position()
            ax.counts_meas, ax.q_meas, ax.meas_t = c, ax.cfg.rad(c), self._clock()
            lo_c, hi_c = ax.cfg.limit_counts
            if not lo_c - 2 <= c <= hi_c + 2:
                raise DriveArmError(f"{ax.cfg.label} is at {ax.q_meas:+.4f} rad ({c} counts), outside its limits "
                                    f"[{ax.cfg.min_rad:g}, {ax.cfg.max_rad:g}] rad: move it inside before arming")
        # 5. the control loop runs
        while self._clock() - t0 <= s.loop_watchdog_s:
            time.sleep(0.005)
        st1 = self._robot_state()
        if (st1["tick"], st1.get("seq")) == (st0["tick"], st0.get("seq")):
            raise DriveArmError(f"the control loop is not advancing (tick {st1['tick']} for {(self._clock() - t0) * 1e3:.0f} ms): "
                                "start the engine before arming")
        # 6. the simulated arm jumps to the real one (at rest), not the other way round
        q_sync = np.array(st1["q"], dtype=float)
        for ax in self._axes:
            q_sync[ax.cfg.joint_index] = ax.q_meas
        try:
            self.engine.sync_to(q_sync)
        except ParamError as exc:
            raise DriveArmError(f"the engine refused the measured pose {np.round(q_sync, 4).tolist()}: {exc}") from exc
        # 7. limits into the drives, read back
        for ax in self._axes:
            d, c = ax.drive, ax.cfg
            lo_c, hi_c = c.limit_counts
            d.set_limits(lo_c, hi_c)
            d.activate_limits(True)
            d.set_max_speed(c.sp_rpm)
            d.set_accel(c.ac_per_s2)
            d.set_decel(c.dec_per_s2)
            if c.peak_current_ma is not None:
                d.set_peak_current(c.peak_current_ma)
            if c.cont_current_ma is not None:
                d.set_cont_current(c.cont_current_ma)
            back = {"GNL": lo_c, "GPL": hi_c, "GSP": c.sp_rpm, "GAC": c.ac_per_s2, "GDEC": c.dec_per_s2}
            for q, want in back.items():
                got = d.query_int(q)
                if got != want:
                    raise DriveArmError(f"{c.label}: {q} reads {got} after loading {want}")
        # 8. target = where it is, then power
        for ax in self._axes:
            ax.drive.load_absolute(ax.counts_meas)
            ax.q_cmd, ax.counts_cmd = ax.q_meas, ax.counts_meas
        for ax in self._axes:
            ax.drive.enable()
        for ax in self._axes:
            ax.drive.timeout_s = s.answer_timeout_s
            ax.clipped = ax.pos_clipped = 0
        for ln in self._lines:
            ln.line.drain()
            ln.outstanding, ln.noise_seen = 0, ln.line.noise_bytes
        with self._pub:
            self._periods.clear()
            self._late.clear()
            self._cycles = self._overruns = 0
            self._clipped_steps = self._pos_clipped_steps = 0
            self._last_cycle_t = None

    def _abort_arm(self, exc: BaseException):
        self._last_error = {"kind": "arm_refused", "message": str(exc), "time": _now_iso(), "t": self._clock()}
        report = self._safe_stop(StopCause("arm_refused", str(exc)), [])
        self._last_error["stop_report"] = report
        self._close_ports()
        self._state = "disarmed"

    def _robot_state(self) -> dict:
        try:
            return self.engine.robot_state()
        except Exception as exc:  # noqa: BLE001
            raise DriveArmError(f"cannot read the engine's robot state: {exc}") from exc

    # ------------------------------------------------------------------------------ streaming
    def _run(self):
        self._priority = _thread_priority() if self.config.stream.realtime else "normal"
        try:
            cause = self._stream()
        except Exception as exc:  # noqa: BLE001
            cause = StopCause("internal_error", f"streamer failed: {exc!r}")
        self._finish(cause)

    def _stream(self) -> StopCause:
        s = self.config.stream
        period, clock = s.period_s, self._clock
        last_key, last_alive, stale_since = None, clock(), None
        t_next = clock()
        prev_start = None
        lo = np.array([a.cfg.min_rad for a in self._axes])
        hi = np.array([a.cfg.max_rad for a in self._axes])
        v_max = np.array([a.cfg.max_speed_rad_s for a in self._axes])
        idx = np.array([a.cfg.joint_index for a in self._axes])
        t_engine_prev = None
        while True:
            req = self._stop_request
            if req is not None:
                return req
            now = clock()
            try:
                st = self.engine.robot_state()
            except Exception as exc:  # noqa: BLE001
                return StopCause("engine_error", f"robot_state() failed: {exc!r}")
            key = (st["tick"], st.get("seq"))
            if key != last_key:
                last_key, last_alive = key, now
            elif now - last_alive > s.loop_watchdog_s:
                return StopCause("loop_stall", f"control loop stalled: tick {st['tick']} unchanged for {(now - last_alive) * 1e3:.0f} ms "
                                               f"(watchdog {s.loop_watchdog_s * 1e3:g} ms)")
            if st["stale_braking"]:
                stale_since = now if stale_since is None else stale_since
                if now - stale_since > s.stale_grace_s:
                    return StopCause("skeleton_stale", f"skeleton stale, engine braking for {now - stale_since:.2f} s "
                                                       f"(grace {s.stale_grace_s:g} s)")
            else:
                stale_since = None
            q = np.asarray(st["q"], dtype=float)[idx]
            if not np.all(np.isfinite(q)):
                return StopCause("engine_error", f"non-finite joint command {q.tolist()}")
            # the step may cover what the engine can move in the engine time since the last sample
            # (at least one period, at most MAX_STEP_PERIODS): an engine inside its speed limit is
            # never cut, however late this thread samples it
            t_engine = st.get("t_s")
            dt = period
            if t_engine is not None and t_engine_prev is not None and t_engine > t_engine_prev:
                dt = min(max(t_engine - t_engine_prev, period), MAX_STEP_PERIODS * period)
            t_engine_prev = t_engine
            q_prev = np.array([a.q_cmd for a in self._axes])
            q_new, cut, pos_cut = bounded_step(q, q_prev, lo, hi, v_max, dt)
            with self._pub:
                for a, qn, c, pc in zip(self._axes, q_new, cut, pos_cut):
                    a.q_cmd = float(qn)
                    a.counts_cmd = a.cfg.counts(a.q_cmd)
                    a.clipped += int(c)
                    a.pos_clipped += int(pc)
                self._clipped_steps += int(cut.any())
                self._pos_clipped_steps += int(pos_cut.any())
            start = clock()
            cause = self._exchange()
            with self._pub:
                if prev_start is not None:
                    self._periods.append(start - prev_start)
                self._late.append(start - t_next)
                self._cycles += 1
                self._last_cycle_t = start
            prev_start = start
            if cause is not None:
                return cause
            t_next += period
            now = clock()
            if now > t_next + period:  # more than a period behind: do not burst, restart the schedule
                with self._pub:
                    self._overruns += 1
                t_next = now
            wait = t_next - clock()
            if wait > 0:
                time.sleep(min(wait, period))

    def _reads_due(self, ln: _Line) -> list:
        s = self.config.stream
        ln.read_acc += len(ln.axes) * s.readback_hz * s.period_s
        reads = []
        while ln.read_acc >= 1.0 - 1e-9:
            ln.read_acc -= 1.0
            a = ln.axes[ln.read_next % len(ln.axes)]
            ln.read_next += 1
            a.reads += 1
            reads.append((a, "OST" if a.reads % OST_EVERY == 0 else "POS", None))
        return reads

    def _cycle_batches(self, ln: _Line) -> list:
        """This cycle's commands on one line, as batches sent in one write each. A batch has
        answers from one drive at most (they come in order; two drives must not talk at once)."""
        reads = self._reads_due(ln)
        if not ln.shared:
            a = ln.axes[0]
            return [[(a, "LA", a.counts_cmd), (a, "M", None), *reads]]
        if self.config.stream.answer_mode == AnswerMode.ANSW2:
            return [[(a, "LA", a.counts_cmd), (a, "M", None), *[r for r in reads if r[0] is a]] for a in ln.axes]
        first = [(a, "LA", a.counts_cmd) for a in ln.axes] + [(None, "M", None)]  # silent, one broadcast M
        return [first + reads[:1], *[[r] for r in reads[1:]]]

    def _exchange(self) -> StopCause | None:
        """One cycle on every port: round r sends batch r of every line, then reads the answers."""
        plans = [(ln, self._cycle_batches(ln)) for ln in self._lines]
        rounds = max(len(b) for _, b in plans)
        timeout = self.config.stream.answer_timeout_s
        for r in range(rounds):
            started = []
            for ln, batches in plans:
                if r >= len(batches):
                    continue
                items = batches[r]
                try:
                    pendings = ln.line.start_batch([(None if a is None else a.drive, cmd, arg) for a, cmd, arg in items], timeout)
                except DriveError as exc:
                    return self._cause_of(exc, ln, items[0][0])
                # answers due, until read: a stop cutting this cycle short skips the unread ones
                ln.outstanding = sum(1 for p in pendings if p is not None and p.kind != "none")
                for a, cmd, _ in items:
                    for x in (ln.axes if a is None else (a,)):
                        x.sent[cmd] += 1
                started.append((ln, items, pendings))
            for ln, items, pendings in started:
                for (a, cmd, _), pending in zip(items, pendings):
                    if pending is None:
                        continue
                    try:
                        ans = a.drive.finish(pending)
                    except (DriveTimeout, PortLost) as exc:  # not read: still due
                        return self._cause_of(exc, ln, a)
                    except DriveError as exc:  # an answer was read (an error string, a garbled line)
                        ln.outstanding -= pending.kind != "none"
                        return self._cause_of(exc, ln, a)
                    ln.outstanding -= pending.kind != "none"
                    if cmd == "POS":
                        cause = self._measured(a, ans)
                        if cause is not None:
                            return cause
                    elif cmd == "OST":
                        try:
                            a.status = OperationStatus.decode(int(ans))
                        except ValueError:
                            return StopCause("drive_error", f"{a.cfg.label}: OST answered {ans!r}", a.cfg.joint, ln.port)
                        if a.status.faults:
                            return StopCause("drive_fault", f"{a.cfg.label} reports {', '.join(a.status.faults)} (OST {a.status.raw})",
                                             a.cfg.joint, ln.port)
                noise = ln.line.noise_bytes - ln.noise_seen
                if noise:
                    ln.noise_seen = ln.line.noise_bytes
                    who = ", ".join(x.cfg.joint for x in ln.axes)
                    return StopCause("line_noise", f"{ln.port}: {noise} byte(s) of line noise around the answers of {who} "
                                                   "(wrong baud, cable or interference): the line cannot be trusted",
                                     ln.axes[0].cfg.joint if not ln.shared else None, ln.port)
        return None

    def _measured(self, a: _Axis, ans: str) -> StopCause | None:
        try:
            c = int(ans)
        except ValueError:
            return StopCause("drive_error", f"{a.cfg.label}: POS answered {ans!r}", a.cfg.joint, a.cfg.port)
        q = a.cfg.rad(c)
        ferr = a.q_cmd - q
        with self._pub:
            a.counts_meas, a.q_meas, a.meas_t, a.ferr = c, q, self._clock(), ferr
        if abs(ferr) > a.cfg.max_following_error_rad:
            return StopCause("following_error", f"{a.cfg.label}: following error {ferr:+.4f} rad exceeds "
                                                f"{a.cfg.max_following_error_rad:g} rad (commanded {a.q_cmd:+.4f}, measured {q:+.4f})",
                             a.cfg.joint, a.cfg.port)
        return None

    @staticmethod
    def _cause_of(exc: DriveError, ln: _Line, a: _Axis | None) -> StopCause:
        joint = a.cfg.joint if a is not None else None
        if isinstance(exc, PortLost):
            return StopCause("port_lost", f"port {ln.port} failed: {exc}", joint, ln.port)
        if isinstance(exc, DriveTimeout):
            return StopCause("drive_timeout", str(exc), joint, ln.port)
        return StopCause("drive_error", str(exc), joint, ln.port)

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
            t.join(self._stop_time() + 2.0)
            if t.is_alive():
                with self._pub:
                    self._last_error = {"kind": "stop_incomplete", "message": f"{cause.kind}: the stream thread did not finish",
                                        "time": _now_iso(), "t": self._clock()}
            return self.status()
        if always:  # not streaming: still tell every reachable drive to stop
            with self._lock:
                if self._state not in ("stopping", "arming"):
                    self._open_for_stop()
                    t_decided, timeline = self._clock(), []
                    report = self._safe_stop(StopCause(cause.kind, cause.message + " (not armed)"), timeline)
                    self._close_ports()
                    self._record_stop(StopCause(cause.kind, cause.message + " (not armed)"), report, t_decided, timeline)
        return self.status()

    def _open_for_stop(self):
        self._lines, self._axes = [], []
        for port, drives in self.config.ports.items():
            try:
                ser = self._open(port, drives[0].baud)
            except Exception:  # noqa: BLE001 - unreachable: nothing to stop there
                continue
            line = McdcLine(ser, name=port, clock=self._clock)
            axes = [_Axis(d, McdcDrive(line, d.node, max(STOP_TIMEOUT_S, self.config.stream.answer_timeout_s),
                                       self.config.stream.answer_mode, name=d.joint)) for d in drives]
            self._lines.append(_Line(port, ser, line, axes))
            self._axes.extend(axes)

    def _stop_time(self) -> float:
        if not self.config.drives:
            return 0.5
        return max(d.max_speed_rad_s / d.max_decel_rad_s2 for d in self.config.drives) * 1.5 + 0.25

    def _finish(self, cause: StopCause):
        t_decided = self._clock()
        self._state = "stopping"
        timeline: list = []
        report = self._safe_stop(cause, timeline)
        self._close_ports()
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

    def _wait_until(self, t: float):
        """Sleep until ``t`` on the streamer's clock (in short steps: the clock is injectable)."""
        while True:
            left = t - self._clock()
            if left <= 0:
                return
            time.sleep(min(left, 0.005))

    def _safe_stop(self, cause: StopCause, timeline: list) -> dict:
        """Every axis at once: ``V0`` to every drive of every port, one non-blocking write per port
        and all ports written before any answer is read, so a silent drive or a stuck port delays
        no other axis. Then the confirmations of all ports together, the rest (``GN`` ~ 0, one
        query per port and round, all ports in parallel; an axis whose ``V0`` was not confirmed
        gets the whole stopping time), then ``DI`` where configured, again on all ports at once.
        Best effort: every failure is reported per joint, none raises. ``timeline`` gets
        ``{"t", "event", "joint"}`` entries (streamer clock)."""
        clock = self._clock
        confirm_s = max(STOP_TIMEOUT_S, self.config.stream.answer_timeout_s)
        report = {a.cfg.joint: {"V0": None, "rest": None, "DI": None} for a in self._axes}
        dead = {cause.port} if cause.kind == "port_lost" and cause.port else set()
        for a in self._axes:
            a.drive.timeout_s = confirm_s

        # 1. V0 everywhere, then its confirmations (answers of a cycle cut short come first: skipped)
        waits = self._send_all("V", 0, "V0", [(ln, list(ln.axes)) for ln in self._lines], dead, report, timeline, skip_due=True)
        self._await_all(waits, clock() + confirm_s, "V0", dead, report, timeline, confirm_s)
        moving = [(ln, a) for ln in self._lines for a in ln.axes
                  if ln.port not in dead and report[a.cfg.joint]["V0"] in ("ok", SENT_UNCONFIRMED)]
        unconfirmed = [(ln, a) for ln in self._lines for a in ln.axes
                       if ln.port not in dead and report[a.cfg.joint]["V0"] not in ("ok", SENT_UNCONFIRMED)]

        # 2. rest: GN ~ 0, or the stopping time
        deadline = clock() + self._stop_time()
        while moving and clock() < deadline:
            self._poll_rest(moving, dead, report, timeline)
            if moving:
                self._wait_until(min(deadline, clock() + 0.005))
        for ln, a in moving:
            report[a.cfg.joint]["rest"] = "port lost" if ln.port in dead else f"still moving after {self._stop_time():.2f} s"
        if unconfirmed:  # no speed to watch: give them the whole stopping time
            self._wait_until(deadline)
            for _, a in unconfirmed:
                report[a.cfg.joint]["rest"] = "unknown (V0 not confirmed)"

        # 3. DI where configured, all ports at once
        for a in self._axes:
            if not a.cfg.disable_on_stop:
                report[a.cfg.joint]["DI"] = "kept enabled (disable_on_stop = false)"
        targets = [(ln, [a for a in ln.axes if a.cfg.disable_on_stop]) for ln in self._lines]
        waits = self._send_all("DI", None, "DI", targets, dead, report, timeline, skip_due=False)
        self._await_all(waits, clock() + confirm_s, "DI", dead, report, timeline, confirm_s)

        # 4. final positions for the status (best effort; not from lines that stopped answering)
        quiet = {ln.port for ln, _ in unconfirmed}
        for ln in self._lines:
            if ln.port in dead or ln.port in quiet:
                continue
            for a in ln.axes:
                try:
                    c = a.drive.position()
                except DriveError:
                    continue
                with self._pub:
                    a.counts_meas, a.q_meas, a.meas_t = c, a.cfg.rad(c), self._clock()
                    a.ferr = None
        return report

    def _send_all(self, cmd: str, arg, key: str, targets, dead: set, report: dict, timeline: list, skip_due: bool) -> dict:
        """``cmd`` to every axis of ``targets`` (``[(line, axes)]``): per line one non-blocking
        write of all its axes' commands, every line before any read. Returns per line what
        :meth:`_await_all` waits for. ``skip_due``: the answers still due from a cycle cut short
        are expected first (and skipped); otherwise unread input is dropped before the write."""
        waits = {}
        confirmed = self.config.stream.answer_mode == AnswerMode.ANSW2
        for ln, axes in targets:
            if not axes:
                continue
            if ln.port in dead:
                for a in axes:
                    report[a.cfg.joint][key] = "port lost"
                continue
            texts = [format_command(a.drive.node, cmd, arg) for a in axes]
            data = b"".join(t.encode("ascii") + b"\r" for t in texts)
            try:
                skip = ln.outstanding if skip_due else 0
                if not skip:
                    ln.line.drain()
                n = ln.line.write_nowait(data, " ".join(texts))
            except PortLost as exc:
                dead.add(ln.port)
                for a in axes:
                    report[a.cfg.joint][key] = f"port lost: {exc}"
                continue
            ln.outstanding = 0
            t = self._clock()
            for a in axes:
                a.sent[cmd] = a.sent.get(cmd, 0) + 1
                timeline.append({"t": t, "event": f"{key} {'sent' if n == len(data) else 'queued'}", "joint": a.cfg.joint})
                if not confirmed:
                    report[a.cfg.joint][key] = SENT_UNCONFIRMED
            waits[ln] = {"unsent": data[n:], "expect": deque([None] * skip + (list(axes) if confirmed else [])), "axes": axes}
        return waits

    def _await_all(self, waits: dict, deadline: float, key: str, dead: set, report: dict, timeline: list, confirm_s: float):
        """Finish what :meth:`_send_all` started, on every line at once, until ``deadline``:
        the rest of a write a full output buffer did not take, and the answers (in order)."""
        clock = self._clock
        while True:
            active, rfds, wfds = False, [], []
            for ln, w in waits.items():
                if ln.port in dead or not (w["unsent"] or w["expect"]):
                    continue
                try:
                    if w["unsent"]:
                        n = ln.line.write_nowait(w["unsent"], key)
                        w["unsent"] = w["unsent"][n:]
                        if not w["unsent"]:
                            timeline.append({"t": clock(), "event": f"{key} sent", "joint": None})
                    if w["expect"]:
                        for text in ln.line.poll_lines():
                            if text in ASYNC_ANSWERS:
                                continue
                            a = w["expect"].popleft()
                            if a is not None:
                                report[a.cfg.joint][key] = "ok" if text == OK else f"error: {text!r}"
                                timeline.append({"t": clock(), "event": f"{key} {'ok' if text == OK else 'error'}",
                                                 "joint": a.cfg.joint})
                            if not w["expect"]:
                                break
                except PortLost as exc:
                    dead.add(ln.port)
                    for a in w["axes"]:
                        if report[a.cfg.joint][key] in (None, SENT_UNCONFIRMED):
                            report[a.cfg.joint][key] = f"port lost: {exc}"
                    continue
                if w["unsent"] or w["expect"]:
                    active = True
                    fd = ln.line.fileno()
                    if fd is not None:
                        (wfds if w["unsent"] else rfds).append(fd)
            left = deadline - clock()
            if not active or left <= 0:
                break
            wait = min(left, 0.002)
            try:
                if rfds or wfds:
                    select.select(rfds, wfds, [], wait)
                else:
                    time.sleep(min(wait, 0.0005))
            except (OSError, ValueError):  # a port closed under us: its read reports it
                time.sleep(0.0005)
        for ln, w in waits.items():
            if ln.port in dead:
                continue
            for a in w["axes"]:
                r = report[a.cfg.joint]
                if w["unsent"] and r[key] in (None, SENT_UNCONFIRMED):
                    r[key] = f"not sent: {ln.port} does not take output (XOFF held?)"
                elif a in w["expect"]:
                    r[key] = f"not confirmed: no answer within {confirm_s * 1e3:.0f} ms"
                    timeline.append({"t": clock(), "event": f"{key} not confirmed", "joint": a.cfg.joint})

    def _poll_rest(self, moving: list, dead: set, report: dict, timeline: list):
        """One round of ``GN`` queries: one drive per line (the first in ``moving``), every line
        written before any is read. Axes found at rest (or on a lost port) leave ``moving``;
        the others go to its end, so every drive of a shared line gets its turn."""
        chosen: dict = {}
        for ln, a in moving:
            if ln.port not in dead and ln.port not in chosen:
                chosen[ln.port] = (ln, a)
        started = []
        for ln, a in chosen.values():
            try:
                started.append((ln, a, a.drive.start("GN")))
            except PortLost:
                dead.add(ln.port)
            except DriveError:
                pass
        for ln, a, pending in started:
            try:
                rpm = int(a.drive.finish(pending))
            except PortLost:
                dead.add(ln.port)
                continue
            except (DriveError, ValueError):
                continue
            if abs(rpm) <= max(2.0, 0.01 * a.cfg.sp_rpm):
                report[a.cfg.joint]["rest"] = True
                timeline.append({"t": self._clock(), "event": "rest", "joint": a.cfg.joint})
                moving.remove((ln, a))
        polled = [(ln, a) for ln, a in chosen.values() if (ln, a) in moving]
        keep = [x for x in moving if x not in polled] + polled
        moving[:] = [x for x in keep if x[0].port not in dead]

    def _close_ports(self):
        for ln in self._lines:
            try:
                ln.serial.close()
            except Exception:  # noqa: BLE001
                pass

    # ------------------------------------------------------------------------------ status
    def status(self) -> dict:
        """Everything about the drives, JSON-able (no I/O: values as last measured)."""
        if self.config is None:
            return {"configured": False, "armed": False, "state": "not configured (serve --drives FILE.toml)"}
        cfg, s = self.config, self.config.stream
        with self._pub:
            periods = np.array(self._periods, dtype=float)
            late = np.array(self._late, dtype=float)
            axes = {a.cfg.joint: a for a in self._axes}
            joints = []
            totals = {"LA": 0, "M": 0, "POS": 0, "OST": 0}
            for d in cfg.drives:
                a = axes.get(d.joint)
                j = {"joint": d.joint, "joint_index": d.joint_index, "port": d.port, "node": d.node,
                     "offset_counts": d.offset_counts, "sign": d.sign, "counts_per_rad": d.counts_per_rad,
                     "min_rad": d.min_rad, "max_rad": d.max_rad, "max_speed_rad_s": d.max_speed_rad_s,
                     "max_following_error_rad": d.max_following_error_rad, "disable_on_stop": d.disable_on_stop,
                     "sp_rpm": d.sp_rpm, "ac_per_s2": d.ac_per_s2, "dec_per_s2": d.dec_per_s2,
                     "commanded_rad": None, "commanded_counts": None, "measured_rad": None, "measured_counts": None,
                     "measured_age_s": None, "following_error_rad": None, "status": None, "commands_sent": None,
                     "clipped_steps": 0, "position_clipped_steps": 0}
                if a is not None:
                    j.update(commanded_rad=a.q_cmd, commanded_counts=a.counts_cmd,
                             measured_rad=a.q_meas, measured_counts=a.counts_meas,
                             measured_age_s=None if a.meas_t is None else self._clock() - a.meas_t,
                             following_error_rad=a.ferr, status=a.status.as_dict() if a.status else None,
                             commands_sent=dict(a.sent), clipped_steps=a.clipped, position_clipped_steps=a.pos_clipped)
                    for k in totals:
                        totals[k] += a.sent[k]
                joints.append(j)
            lines = {ln.port: ln for ln in self._lines}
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
                "notes": list(self._notes),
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
