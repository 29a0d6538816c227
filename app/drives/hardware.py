"""The MCDC drives of a drives file as one hardware interface, in ros2_control's shape.

* :meth:`McdcHardware.on_activate` — arming, phase by phase over all drives: open every port;
  set the answer mode and check every drive answers (``ANSW``, ``GNODEADR`` = its node); refuse a
  drive whose ``OST`` shows a fault; read every position (``POS``) and refuse one outside its
  limits; check the control loop is advancing; ``engine.sync_to(measured)``, the bumpless
  start: the simulated arm is put at rest where the real one is (no jump), before anything is
  loaded into a drive; load and read back the limits (``LL`` lower/upper, ``APL1``, ``SP``,
  ``AC``, ``DEC``, ``LPC``, ``LCC``); load the measured position as target (``LA``); ``EN`` last;
* :meth:`McdcHardware.write` — one 5 ms cycle on every port: ``LA<counts>`` + ``M`` per drive
  (``answer_mode = 2``: both confirmed "OK"; ``1``: silent ``LA`` per drive and one ``M`` per
  line, a broadcast when shared), all ports in lock step, and the read-backs due (``readback_hz``
  per drive, round robin, every tenth an ``OST``) in the same writes. Every answer is checked by
  the :mod:`~app.drives.interlocks` as it arrives; the first cause found ends the cycle;
* :meth:`McdcHardware.read` — the state interfaces: commanded and measured positions, as last
  answered (no I/O of its own: the drives answer the read-backs within :meth:`write`'s cycle);
* :meth:`McdcHardware.on_deactivate` — the safe stop (:mod:`~app.drives.safe_stop`).

Values that :meth:`~app.drives.streamer.DriveStreamer.status` publishes are written under
``lock``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from app.drives import interlocks
from app.drives.config import DriveConfig
from app.drives.interlocks import StopCause
from app.drives.protocol.drive import McdcDrive
from app.drives.protocol.errors import DriveError, DriveTimeout, PortLost
from app.drives.protocol.framing import AnswerMode
from app.drives.protocol.line import McdcLine, open_port
from app.drives.protocol.status import OperationStatus
from app.drives.safe_stop import STOP_TIMEOUT_S, safe_stop
from app.errors import ParamError, RiskspaceError

OST_EVERY = 10  # every tenth read-back of a drive is its status register
ARM_TIMEOUT_S = 0.2  # answers during arming (settings, EEPROM reads) may be slower than streaming ones


class DriveArmError(RiskspaceError):
    """Arming was refused; the message names the joint / port and the reason."""


@dataclass(eq=False)
class Axis:
    """One joint's drive: its command and state interfaces and its counters."""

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
    clipped: int = 0  # cycles whose step the streamer cut to the speed limit
    pos_clipped: int = 0  # cycles whose command it cut to [min_rad, max_rad]

    def __post_init__(self):
        self.sent = {"LA": 0, "M": 0, "POS": 0, "OST": 0}


@dataclass(eq=False)
class Line:
    """One port and the axes wired to it."""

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


@dataclass(frozen=True)
class JointStates:
    """Per axis (in :attr:`McdcHardware.axes` order): commanded and measured positions [rad]
    (NaN: not measured yet)."""

    commanded: np.ndarray
    measured: np.ndarray


class McdcHardware:
    """The drives of ``config`` on their ports. ``clock`` is the answer deadlines' and the
    measurements' clock; ``port_opener(port, baud)`` opens a serial port; ``lock`` guards what
    is published."""

    def __init__(self, config, clock, port_opener, lock):
        self.config = config
        self.clock = clock
        self._open = port_opener or self._open_port
        self.lock = lock
        self.lines: list[Line] = []
        self.axes: list[Axis] = []
        self.notes: list[str] = []
        self._engine = None  # the engine armed by on_activate: on_deactivate lowers its guard

    def _open_port(self, port: str, baud: int):
        return open_port(port, baud, xonxoff=self.config.stream.xonxoff)

    def _open_lines(self, timeout_s: float, *, strict: bool):
        """Every port of the file with its drives; ``strict``: a port that does not open refuses
        the arming, else it is left out (nothing can be stopped there)."""
        s = self.config.stream
        self.lines, self.axes = [], []
        for port, drives in self.config.ports.items():
            try:
                ser = self._open(port, drives[0].baud)
            except Exception as exc:  # noqa: BLE001
                if not strict:
                    continue
                raise DriveArmError(f"cannot open {port} for {', '.join(d.joint for d in drives)}: {exc}") from exc
            line = McdcLine(ser, name=port, clock=self.clock)
            axes = [Axis(d, McdcDrive(line, d.node, timeout_s, s.answer_mode, name=d.joint)) for d in drives]
            self.lines.append(Line(port, ser, line, axes))
            self.axes.extend(axes)

    # ------------------------------------------------------------------------------ on_activate
    def on_activate(self, engine):
        """Arm (see the module docstring). Raises :class:`DriveArmError`, naming the joint and
        the reason; the caller stops what was reached and closes the ports."""
        s = self.config.stream
        self.notes = []
        st0, t0 = _robot_state(engine), self.clock()
        self._open_lines(max(ARM_TIMEOUT_S, s.answer_timeout_s), strict=True)
        self._check_answers()
        self._check_no_fault()
        self._measure_inside_limits()
        st1 = self._check_loop_runs(engine, st0, t0)
        q_sync = self._measured_pose(st1)
        self._engine = engine
        _engine_armed(engine, True)  # from here the engine refuses reset/step/scenario/task/controller
        try:  # the simulated arm jumps to the real one (at rest), not the other way round
            engine.sync_to(q_sync)
        except ParamError as exc:
            raise DriveArmError(f"the engine refused the measured pose {np.round(q_sync, 4).tolist()}: {exc}") from exc
        self._load_limits()
        for ax in self.axes:  # target = where it is, then power
            ax.drive.load_absolute(ax.counts_meas)
            ax.q_cmd, ax.counts_cmd = ax.q_meas, ax.counts_meas
        for ax in self.axes:
            ax.drive.enable()
        for ax in self.axes:
            ax.drive.timeout_s = s.answer_timeout_s
        for ln in self.lines:
            ln.line.drain()
            ln.outstanding, ln.noise_seen = 0, ln.line.noise_bytes

    def _check_answers(self):
        for ax in self.axes:
            try:
                addr = ax.drive.connect(self.config.stream.answer_mode)
            except DriveTimeout as exc:
                raise DriveArmError(f"{ax.cfg.label} does not answer: check power, cable, baud ({ax.cfg.baud}) and node number ({exc})") from exc
            except DriveError as exc:
                raise DriveArmError(f"{ax.cfg.label} refused the answer mode: {exc}") from exc
            if ax.cfg.node is not None and addr != ax.cfg.node:
                raise DriveArmError(f"{ax.cfg.label}: the drive answering reports node {addr}, not {ax.cfg.node}")

    def _check_no_fault(self):
        for ax in self.axes:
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
                self.notes.append(f"{ax.cfg.joint}: ENCRES not verified (GENCRES not answered)")

    def _measure_inside_limits(self):
        for ax in self.axes:
            c = ax.drive.position()
            ax.counts_meas, ax.q_meas, ax.meas_t = c, ax.cfg.rad(c), self.clock()
            lo_c, hi_c = ax.cfg.limit_counts
            if not lo_c - 2 <= c <= hi_c + 2:
                raise DriveArmError(f"{ax.cfg.label} is at {ax.q_meas:+.4f} rad ({c} counts), outside its limits "
                                    f"[{ax.cfg.min_rad:g}, {ax.cfg.max_rad:g}] rad: move it inside before arming")

    def _check_loop_runs(self, engine, st0: dict, t0: float) -> dict:
        watchdog_s = self.config.stream.loop_watchdog_s
        while self.clock() - t0 <= watchdog_s:
            time.sleep(0.005)
        st1 = _robot_state(engine)
        if (st1["tick"], st1.get("seq")) == (st0["tick"], st0.get("seq")):
            raise DriveArmError(f"the control loop is not advancing (tick {st1['tick']} for {(self.clock() - t0) * 1e3:.0f} ms): "
                                "start the engine before arming")
        return st1

    def _measured_pose(self, st: dict) -> np.ndarray:
        """The engine's pose ``st["q"]`` with every driven joint at its measured angle."""
        q_sync = np.array(st["q"], dtype=float)
        for ax in self.axes:
            q_sync[ax.cfg.joint_index] = ax.q_meas
        return q_sync

    def _load_limits(self):
        for ax in self.axes:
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

    # ------------------------------------------------------------------------------ read / write
    def read(self) -> JointStates:
        with self.lock:
            return JointStates(np.array([a.q_cmd for a in self.axes]),
                               np.array([np.nan if a.q_meas is None else a.q_meas for a in self.axes]))

    def write(self, q_cmd) -> StopCause | None:
        """Command ``q_cmd`` [rad, per axis] and run one cycle on every port: round r sends
        batch r of every line, then reads the answers. Returns the first interlock's cause."""
        with self.lock:
            for a, q in zip(self.axes, q_cmd):
                a.q_cmd = float(q)
                a.counts_cmd = a.cfg.counts(a.q_cmd)
        plans = [(ln, self._cycle_batches(ln)) for ln in self.lines]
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
                    return interlocks.answer_failed(exc, ln.port, _joint(items[0][0]))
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
                        return interlocks.answer_failed(exc, ln.port, a.cfg.joint)
                    except DriveError as exc:  # an answer was read (an error string, a garbled line)
                        ln.outstanding -= pending.kind != "none"
                        return interlocks.answer_failed(exc, ln.port, a.cfg.joint)
                    ln.outstanding -= pending.kind != "none"
                    cause = self._read_back(ln, a, cmd, ans)
                    if cause is not None:
                        return cause
                noise = ln.line.noise_bytes - ln.noise_seen
                if noise:
                    ln.noise_seen = ln.line.noise_bytes
                    return interlocks.line_noise(ln.port, noise, [x.cfg.joint for x in ln.axes])
        return None

    def _read_back(self, ln: Line, a: Axis, cmd: str, ans: str) -> StopCause | None:
        """A ``POS`` or ``OST`` answer into the axis' state, checked."""
        if cmd == "POS":
            try:
                c = int(ans)
            except ValueError:
                return interlocks.bad_answer(a.cfg, "POS", ans, a.cfg.port)
            q = a.cfg.rad(c)
            with self.lock:
                a.counts_meas, a.q_meas, a.meas_t, a.ferr = c, q, self.clock(), a.q_cmd - q
            return interlocks.following_error(a.cfg, a.q_cmd, q)
        if cmd == "OST":
            try:
                a.status = OperationStatus.decode(int(ans))
            except ValueError:
                return interlocks.bad_answer(a.cfg, "OST", ans, ln.port)
            return interlocks.drive_fault(a.cfg, a.status, ln.port)
        return None

    def _reads_due(self, ln: Line) -> list:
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

    def _cycle_batches(self, ln: Line) -> list:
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

    def joint_status(self) -> list[dict]:
        """Per drive of the file: its settings and, once opened, its interfaces and counters
        (JSON-able; the caller holds :attr:`lock`)."""
        axes = {a.cfg.joint: a for a in self.axes}
        joints = []
        for d in self.config.drives:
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
                         measured_age_s=None if a.meas_t is None else self.clock() - a.meas_t,
                         following_error_rad=a.ferr, status=a.status.as_dict() if a.status else None,
                         commands_sent=dict(a.sent), clipped_steps=a.clipped, position_clipped_steps=a.pos_clipped)
            joints.append(j)
        return joints

    # ------------------------------------------------------------------------------ on_deactivate
    def open_for_stop(self):
        """Open what can be opened, to stop drives that are not armed (an estop when disarmed)."""
        self._open_lines(max(STOP_TIMEOUT_S, self.config.stream.answer_timeout_s), strict=False)

    def on_deactivate(self, cause: StopCause, timeline: list) -> dict:
        """The safe stop: V0 to every axis at once, rest, DI. Returns the per-joint report. Then
        the engine's armed guard comes down (it stays up if the stop itself failed)."""
        report = safe_stop(self, cause, timeline)
        _engine_armed(getattr(self, "_engine", None), False)
        return report

    def close(self):
        for ln in self.lines:
            try:
                ln.serial.close()
            except Exception:  # noqa: BLE001
                pass


def _joint(a: Axis | None) -> str | None:
    return None if a is None else a.cfg.joint


def _engine_armed(engine, armed: bool) -> None:
    """The engine's armed guard (app.runtime.state_buffer: the flag the loop's command handling
    reads), for both the in-process and the out-of-process engine; engines without one (test
    fakes) have nothing to guard."""
    buf = getattr(engine, "state_out", None)
    if buf is not None and hasattr(buf, "set_armed"):
        buf.set_armed(armed)


def _robot_state(engine) -> dict:
    try:
        return engine.robot_state()
    except Exception as exc:  # noqa: BLE001
        raise DriveArmError(f"cannot read the engine's robot state: {exc}") from exc
