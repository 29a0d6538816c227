"""The drives file (TOML, DESIGN §5): which MCDC drive moves which joint, and how.

One ``[[drive]]`` table per joint, an optional ``[stream]`` table for the streamer::

    [stream]                      # all optional
    period_ms = 5.0               # command period (the paper: 5 ms, 200 Hz)
    answer_mode = 2               # 2: every LA/M confirmed "OK"; 1: silent LA + one M per line
    readback_hz = 25.0            # measured-position read-back per drive (round robin per port)
    answer_timeout_ms = 15.0      # a drive that does not answer within this trips the stop
    loop_watchdog_ms = 15.0       # control loop tick not advancing for longer: stop
    stale_grace_s = 0.5           # skeleton stale (engine braking) for longer: stop
    max_line_utilisation = 0.8    # share of the period the RS-232 traffic may take
    xonxoff = true                # manual: XON/XOFF for rapid command sequences
    realtime = true               # ask for SCHED_FIFO for the stream thread (if permitted)

    [[drive]]
    joint = "elbow"               # or its index 0..5 (RobotModel.joint_names order)
    port = "/dev/ttyUSB3"
    node = 4                      # optional: only when several drives share the port
    baud = 115200
    encres = 2048                 # counts per motor revolution (4 x encoder lines) ...
    gear_ratio = 66.0             # ... and the gearbox: counts_per_rad = encres * gear / 2 pi
    # counts_per_rad = 21512.3    # or give it directly (with encres or gear_ratio)
    offset_counts = 0             # drive reading when the joint is at q = 0 rad
    sign = 1                      # +1: counts grow with q; -1: they shrink
    min_rad = -2.4                # position limits (inside the robot's joint limits)
    max_rad = 2.4
    max_speed_rad_s = 3.0
    max_accel_rad_s2 = 60.0
    max_decel_rad_s2 = 60.0
    peak_current_ma = 4000        # optional: LPC, LCC are loaded only when given
    cont_current_ma = 1500
    max_following_error_rad = 0.2
    disable_on_stop = true        # DI after the axis is at rest (false: keep holding, e.g. gravity)

Conversions (FAULHABER encoder units, DESIGN §4): ``counts = offset + sign * counts_per_rad * q``
with ``counts_per_rad = ENCRES * gear_ratio / (2 pi)``; motor speed ``rpm = (rad/s) * gear_ratio *
60 / (2 pi) = (rad/s) * counts_per_rad * 60 / ENCRES``; motor acceleration ``1/s^2 = (rad/s^2) *
counts_per_rad / ENCRES`` (motor revolutions per s^2).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from app.drives.protocol import BAUD_RATES
from app.errors import ConfigError, ParamError

INT32_MAX = 2**31 - 1


@dataclass(frozen=True)
class JointLimits:
    """The robot's joints (names in RobotModel.joint_names order) and their limits."""

    names: tuple[str, ...]
    q_min_rad: tuple[float, ...]
    q_max_rad: tuple[float, ...]
    v_max_rad_s: tuple[float, ...]
    a_max_rad_s2: tuple[float, ...]

    @classmethod
    def ntu_arm(cls) -> "JointLimits":
        """From the DH table (robot_description/ntu_arm.dh.toml), the source of the URDF's
        limits; read without building the pinocchio model."""
        from app.robot.dh import load_dh

        dh = load_dh()
        j = dh.joints
        return cls(tuple(x.name for x in j), tuple(x.q_min_rad for x in j), tuple(x.q_max_rad for x in j),
                   tuple(x.v_max_rad_s for x in j), tuple(x.a_max_rad_s2 for x in j))

    @classmethod
    def from_robot(cls, robot) -> "JointLimits":
        return cls(tuple(robot.joint_names), tuple(map(float, robot.q_min_rad)), tuple(map(float, robot.q_max_rad)),
                   tuple(map(float, robot.v_max_rad_s)), tuple(map(float, robot.a_max_rad_s2)))


@dataclass(frozen=True)
class StreamConfig:
    period_s: float = 0.005
    answer_mode: int = 2
    readback_hz: float = 25.0
    # 15 ms: a one-drive 115200-baud exchange is 2.7 ms on the wire (docs/drives.md, "Stopping");
    # with the drive's processing, a 1 ms USB latency timer each way and scheduling it stays < 7 ms
    answer_timeout_s: float = 0.015
    loop_watchdog_s: float = 0.015  # 15 ticks of the 1 kHz loop; + one period + host jitter inside the 40 ms stop budget
    stale_grace_s: float = 0.5
    max_line_utilisation: float = 0.8
    xonxoff: bool = True
    realtime: bool = True

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.period_s


@dataclass(frozen=True)
class DriveConfig:
    """One joint's drive. Positions [rad] at the joint, counts at the motor encoder."""

    joint: str
    joint_index: int
    port: str
    node: int | None
    baud: int
    counts_per_rad: float
    encres: float
    gear_ratio: float
    offset_counts: int
    sign: int
    min_rad: float
    max_rad: float
    max_speed_rad_s: float
    max_accel_rad_s2: float
    max_decel_rad_s2: float
    peak_current_ma: int | None
    cont_current_ma: int | None
    max_following_error_rad: float
    disable_on_stop: bool
    index: int = 0  # position in the file (for messages)

    # -- conversions
    def counts(self, q_rad: float) -> int:
        """Joint angle [rad] -> drive position [counts] (rounded)."""
        return int(round(self.offset_counts + self.sign * self.counts_per_rad * q_rad))

    def rad(self, counts: float) -> float:
        """Drive position [counts] -> joint angle [rad]."""
        return (counts - self.offset_counts) * self.sign / self.counts_per_rad

    def rpm(self, rad_s: float) -> float:
        """Joint speed [rad/s] -> motor speed [rpm] = rad/s * gear * 60 / 2pi."""
        return rad_s * self.counts_per_rad * 60.0 / self.encres

    def rad_s(self, rpm: float) -> float:
        """Motor speed [rpm] -> joint speed [rad/s]."""
        return rpm * self.encres / (60.0 * self.counts_per_rad)

    def motor_accel(self, rad_s2: float) -> float:
        """Joint acceleration [rad/s^2] -> motor acceleration [1/s^2] (AC, DEC units)."""
        return rad_s2 * self.counts_per_rad / self.encres

    @property
    def limit_counts(self) -> tuple[int, int]:
        """(lower, upper) position limits in counts, ordered (sign -1 swaps them)."""
        a, b = self.counts(self.min_rad), self.counts(self.max_rad)
        return (a, b) if a <= b else (b, a)

    @property
    def sp_rpm(self) -> int:
        """``SP`` loaded into the drive: the speed limit, rounded up to a whole rpm."""
        return max(1, math.ceil(self.rpm(self.max_speed_rad_s) - 1e-9))

    @property
    def ac_per_s2(self) -> int:
        return max(1, math.ceil(self.motor_accel(self.max_accel_rad_s2) - 1e-9))

    @property
    def dec_per_s2(self) -> int:
        return max(1, math.ceil(self.motor_accel(self.max_decel_rad_s2) - 1e-9))

    @property
    def label(self) -> str:
        node = f" node {self.node}" if self.node is not None else ""
        return f"{self.joint} ({self.port}{node})"

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "index"}


@dataclass(frozen=True)
class DrivesConfig:
    drives: tuple[DriveConfig, ...]
    stream: StreamConfig = field(default_factory=StreamConfig)
    joints: JointLimits | None = None
    source: str | None = None

    @property
    def ports(self) -> dict[str, list[DriveConfig]]:
        """Drives by port, in file order."""
        out: dict[str, list[DriveConfig]] = {}
        for d in self.drives:
            out.setdefault(d.port, []).append(d)
        return out

    def joint_limits(self, missing: str = "robot"):
        """Per-joint limits ``(q_min_rad, q_max_rad, v_max_rad_s, a_max_rad_s2)``, four float
        arrays in robot joint order (``joints.names``, RobotModel.joint_names). A joint with a
        drive has the drive's ``min_rad``, ``max_rad``, ``max_speed_rad_s`` and the smaller of
        ``max_accel_rad_s2`` / ``max_decel_rad_s2``; a joint without one has the robot's value
        (``missing="robot"``) or NaN (``missing="nan"``). The drive's limits lie inside the
        robot's position limits (checked on load) but may be looser in speed or acceleration, so
        an engine takes the tighter of both: ``np.minimum(robot_v, v)`` (``np.fmin`` with NaN)."""
        import numpy as np

        if missing not in ("robot", "nan"):
            raise ValueError(f"missing must be 'robot' or 'nan', got {missing!r}")
        j = self.joints or JointLimits.ntu_arm()
        n = len(j.names)
        if missing == "robot":
            out = [np.array(x, dtype=float) for x in (j.q_min_rad, j.q_max_rad, j.v_max_rad_s, j.a_max_rad_s2)]
        else:
            out = [np.full(n, np.nan) for _ in range(4)]
        for d in self.drives:
            i = d.joint_index
            out[0][i], out[1][i], out[2][i] = d.min_rad, d.max_rad, d.max_speed_rad_s
            out[3][i] = min(d.max_accel_rad_s2, d.max_decel_rad_s2)
        return tuple(out)

    def by_joint(self, joint: str) -> DriveConfig:
        for d in self.drives:
            if d.joint == joint:
                return d
        raise KeyError(joint)

    @classmethod
    def load(cls, path, joints: JointLimits | None = None) -> "DrivesConfig":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"drives file {path} not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"cannot read drives file {path}: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"drives file {path} is not valid TOML: {exc}") from exc
        return cls.from_dict(data, joints=joints, source=str(path))

    @classmethod
    def from_dict(cls, data: dict, joints: JointLimits | None = None, source: str | None = None) -> "DrivesConfig":
        joints = joints or JointLimits.ntu_arm()
        where = f" in {source}" if source else ""
        unknown = set(data) - {"drive", "stream"}
        if unknown:
            raise ConfigError(f"unknown top-level key(s) {sorted(unknown)}{where}: the drives file has [[drive]] tables and an optional [stream] table")
        stream = _stream(data.get("stream", {}))
        raw = data.get("drive")
        if not isinstance(raw, list) or not raw or not all(isinstance(d, dict) for d in raw):
            raise ConfigError(f"no [[drive]] tables{where}: add one [[drive]] per joint ({', '.join(joints.names)})")
        drives = tuple(_drive(i, d, joints, stream) for i, d in enumerate(raw))
        _check_together(drives)
        return cls(drives, stream, joints, source)


# ------------------------------------------------------------------------------------ validation
_DRIVE_KEYS = {
    "joint", "port", "node", "baud", "counts_per_rad", "encres", "gear_ratio", "offset_counts", "sign", "min_rad",
    "max_rad", "max_speed_rad_s", "max_accel_rad_s2", "max_decel_rad_s2", "peak_current_ma", "cont_current_ma",
    "max_following_error_rad", "disable_on_stop",
}
_STREAM_KEYS = {"period_ms", "answer_mode", "readback_hz", "answer_timeout_ms", "loop_watchdog_ms", "stale_grace_s",
                "max_line_utilisation", "xonxoff", "realtime"}


def _num(field_: str, v, *, positive=False, nonneg=False, integer=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ParamError(field_, f"must be a finite number, got {v!r}")
    if integer and not float(v).is_integer():
        raise ParamError(field_, f"must be a whole number, got {v!r}")
    if positive and not v > 0:
        raise ParamError(field_, f"must be > 0, got {v!r}")
    if nonneg and v < 0:
        raise ParamError(field_, f"must be >= 0, got {v!r}")
    return float(v)


def _stream(s) -> StreamConfig:
    if not isinstance(s, dict):
        raise ConfigError("[stream] must be a table")
    unknown = set(s) - _STREAM_KEYS
    if unknown:
        raise ConfigError(f"unknown key(s) {sorted(unknown)} in [stream]; valid: {', '.join(sorted(_STREAM_KEYS))}")
    d = StreamConfig()
    period = _num("stream.period_ms", s.get("period_ms", d.period_s * 1e3), positive=True) / 1e3
    if not 0.001 <= period <= 0.1:
        raise ParamError("stream.period_ms", f"must be 1..100 ms, got {period * 1e3:g}")
    mode = s.get("answer_mode", d.answer_mode)
    if mode not in (1, 2) or isinstance(mode, bool):
        raise ParamError("stream.answer_mode", f"must be 1 (silent LA + M per line) or 2 (every command confirmed 'OK'), got {mode!r}")
    readback = _num("stream.readback_hz", s.get("readback_hz", d.readback_hz), positive=True)
    if readback > 1.0 / period:
        raise ParamError("stream.readback_hz", f"must be <= the command rate {1.0 / period:g} Hz, got {readback:g}")
    timeout = _num("stream.answer_timeout_ms", s.get("answer_timeout_ms", d.answer_timeout_s * 1e3), positive=True) / 1e3
    watchdog = _num("stream.loop_watchdog_ms", s.get("loop_watchdog_ms", d.loop_watchdog_s * 1e3), positive=True) / 1e3
    grace = _num("stream.stale_grace_s", s.get("stale_grace_s", d.stale_grace_s), nonneg=True)
    util = _num("stream.max_line_utilisation", s.get("max_line_utilisation", d.max_line_utilisation), positive=True)
    if util > 1.0:
        raise ParamError("stream.max_line_utilisation", f"must be in (0, 1], got {util:g}")
    xonxoff = s.get("xonxoff", d.xonxoff)
    if not isinstance(xonxoff, bool):
        raise ParamError("stream.xonxoff", f"must be true or false, got {xonxoff!r}")
    realtime = s.get("realtime", d.realtime)
    if not isinstance(realtime, bool):
        raise ParamError("stream.realtime", f"must be true or false, got {realtime!r}")
    return StreamConfig(period, int(mode), readback, timeout, watchdog, grace, util, xonxoff, realtime)


def _drive(i: int, d: dict, joints: JointLimits, stream: StreamConfig) -> DriveConfig:
    f = lambda key: f"drive[{i}].{key}"  # noqa: E731
    unknown = set(d) - _DRIVE_KEYS
    if unknown:
        raise ConfigError(f"unknown key(s) {sorted(unknown)} in drive[{i}]; valid: {', '.join(sorted(_DRIVE_KEYS))}")
    for key in ("joint", "port", "baud"):
        if key not in d:
            raise ParamError(f(key), "missing")
    j = d["joint"]
    if isinstance(j, bool) or not isinstance(j, (str, int)):
        raise ParamError(f("joint"), f"must be a joint name or index, got {j!r}")
    if isinstance(j, int):
        if not 0 <= j < len(joints.names):
            raise ParamError(f("joint"), f"index {j} out of range 0..{len(joints.names) - 1} ({', '.join(joints.names)})")
        ji = j
    elif j in joints.names:
        ji = joints.names.index(j)
    else:
        raise ParamError(f("joint"), f"unknown joint {j!r}; choose one of {', '.join(joints.names)} (or 0..{len(joints.names) - 1})")
    name = joints.names[ji]
    fj = lambda key: f"drive[{i}].{key} ({name})"  # noqa: E731
    port = d["port"]
    if not isinstance(port, str) or not port.strip():
        raise ParamError(fj("port"), f"must be a device path such as /dev/ttyUSB0, got {port!r}")
    node = d.get("node")
    if node is not None:
        if isinstance(node, bool) or not isinstance(node, int) or not 1 <= node <= 255:
            raise ParamError(fj("node"), f"must be 1..255 (omit it for a drive alone on its port, factory address 0), got {node!r}")
    baud = d["baud"]
    if baud not in BAUD_RATES or isinstance(baud, bool):
        raise ParamError(fj("baud"), f"must be one of {', '.join(map(str, BAUD_RATES))} (the MCDC rates), got {baud!r}")

    cpr = d.get("counts_per_rad")
    encres = d.get("encres")
    gear = d.get("gear_ratio")
    if cpr is not None:
        cpr = _num(fj("counts_per_rad"), cpr, positive=True)
    if encres is not None:
        encres = _num(fj("encres"), encres, positive=True, integer=True)
    if gear is not None:
        gear = _num(fj("gear_ratio"), gear, positive=True)
    if cpr is None:
        if encres is None or gear is None:
            raise ParamError(fj("counts_per_rad"), "missing: give counts_per_rad, or encres and gear_ratio (counts_per_rad = encres * gear_ratio / 2 pi)")
        cpr = encres * gear / (2 * math.pi)
    elif encres is None and gear is None:
        raise ParamError(fj("encres"), "missing: speeds convert to motor rpm through ENCRES; give encres (or gear_ratio) with counts_per_rad")
    elif encres is None:
        encres = cpr * 2 * math.pi / gear
    elif gear is None:
        gear = cpr * 2 * math.pi / encres
    elif not math.isclose(cpr, encres * gear / (2 * math.pi), rel_tol=1e-6):
        raise ParamError(fj("counts_per_rad"), f"{cpr:g} disagrees with encres * gear_ratio / 2 pi = {encres * gear / (2 * math.pi):g}: give two of the three")

    offset = d.get("offset_counts", 0)
    _num(fj("offset_counts"), offset, integer=True)
    offset = int(offset)
    sign = d.get("sign", 1)
    if sign not in (1, -1) or isinstance(sign, bool):
        raise ParamError(fj("sign"), f"must be +1 or -1, got {sign!r}")

    lo_r, hi_r = joints.q_min_rad[ji], joints.q_max_rad[ji]
    lo = _num(fj("min_rad"), d.get("min_rad", lo_r))
    hi = _num(fj("max_rad"), d.get("max_rad", hi_r))
    if lo < lo_r - 1e-12:
        raise ParamError(fj("min_rad"), f"{lo:g} rad is below the robot's joint limit {lo_r:g} rad")
    if hi > hi_r + 1e-12:
        raise ParamError(fj("max_rad"), f"{hi:g} rad is above the robot's joint limit {hi_r:g} rad")
    if not lo < hi:
        raise ParamError(fj("min_rad"), f"must be below max_rad ({lo:g} >= {hi:g})")
    vmax = _num(fj("max_speed_rad_s"), d.get("max_speed_rad_s", joints.v_max_rad_s[ji]), positive=True)
    amax = _num(fj("max_accel_rad_s2"), d.get("max_accel_rad_s2", joints.a_max_rad_s2[ji]), positive=True)
    dmax = _num(fj("max_decel_rad_s2"), d.get("max_decel_rad_s2", amax), positive=True)
    peak = d.get("peak_current_ma")
    cont = d.get("cont_current_ma")
    if peak is not None:
        peak = int(_num(fj("peak_current_ma"), peak, positive=True, integer=True))
    if cont is not None:
        cont = int(_num(fj("cont_current_ma"), cont, positive=True, integer=True))
    if peak is not None and cont is not None and cont > peak:
        raise ParamError(fj("cont_current_ma"), f"{cont} mA is above peak_current_ma {peak} mA")
    ferr = _num(fj("max_following_error_rad"), d.get("max_following_error_rad", 0.2), positive=True)
    step = vmax * stream.period_s
    if ferr <= step:
        raise ParamError(fj("max_following_error_rad"), f"{ferr:g} rad is below one command step ({step:g} rad at {vmax:g} rad/s): it would trip at speed")
    dis = d.get("disable_on_stop", True)
    if not isinstance(dis, bool):
        raise ParamError(fj("disable_on_stop"), f"must be true or false, got {dis!r}")

    drv = DriveConfig(name, ji, port.strip(), node, int(baud), cpr, float(encres), float(gear), offset, int(sign), lo, hi,
                      vmax, amax, dmax, peak, cont, ferr, dis, i)
    lc, uc = drv.limit_counts
    if max(abs(lc), abs(uc)) > INT32_MAX:
        raise ParamError(fj("counts_per_rad"), f"position limits {lc}..{uc} counts exceed the drive's 32-bit range")
    if not lc < 0 < uc:
        raise ParamError(fj("offset_counts"), f"the limits are {lc}..{uc} counts: LL sets the lower limit with a negative and the upper "
                         "with a positive value, so the drive's count range must contain 0 (home the drive inside the joint range)")
    if drv.sp_rpm > 30000:
        raise ParamError(fj("max_speed_rad_s"), f"{vmax:g} rad/s is {drv.rpm(vmax):.0f} motor rpm: check counts_per_rad / encres")
    return drv


def _check_together(drives: tuple[DriveConfig, ...]):
    seen: dict[int, DriveConfig] = {}
    for d in drives:
        if d.joint_index in seen:
            raise ParamError(f"drive[{d.index}].joint", f"{d.joint} is already driven by drive[{seen[d.joint_index].index}] ({seen[d.joint_index].port})")
        seen[d.joint_index] = d
    by_port: dict[str, list[DriveConfig]] = {}
    for d in drives:
        by_port.setdefault(d.port, []).append(d)
    for port, ds in by_port.items():
        if len({d.baud for d in ds}) > 1:
            first = ds[0]
            other = next(d for d in ds if d.baud != first.baud)
            raise ParamError(f"drive[{other.index}].baud", f"{port} runs at {first.baud} baud for {first.joint} but {other.baud} for {other.joint}: one rate per line")
        if len(ds) > 1:
            for d in ds:
                if d.node is None:
                    raise ParamError(f"drive[{d.index}].node", f"{port} is shared by {', '.join(x.joint for x in ds)}: every drive on it needs its node number")
            nodes: dict[int, DriveConfig] = {}
            for d in ds:
                if d.node in nodes:
                    raise ParamError(f"drive[{d.index}].node", f"node {d.node} on {port} is taken by {nodes[d.node].joint}")
                nodes[d.node] = d


__all__ = ["DriveConfig", "DrivesConfig", "JointLimits", "StreamConfig"]
