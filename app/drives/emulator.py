"""MCDC 3006 S drives on pseudo-terminals, for running and testing without hardware.

:class:`DriveEmulator` opens one pseudo-terminal per port (``os.openpty``, raw mode) with one or
more :class:`EmulatedDrive` on it, each with a node address. Open the printed device path with
pyserial as if it were the drive's RS-232 port.

What a drive does (FAULHABER ASCII protocol, see :mod:`app.drives.protocol`):

* parser: ``[node]COMMAND[argument]<CR>``, case-insensitive, spaces ignored; a node selects one
  drive, no node reaches every drive on the line (several answers at once collide into noise,
  as on a real net); unknown commands answer ``Unknown command!``, bad or missing arguments
  ``Invalid parameter!``, known but unsupported ones ``Command not available!``;
* answer modes: ANSW0/1 answer queries only (ANSW1 also the asynchronous "p" of NP), ANSW2
  answers "OK" to every executed command; errors are answered in every mode;
* motion, simulated at ~1 kHz in its own thread: ``LA``/``LR`` + ``M`` run a trapezoidal profile
  (SP [rpm], AC/DEC [1/s^2 = motor rev/s^2]) toward the target, retargeted on every ``M``;
  ``V`` runs at a velocity (``V0`` stops with DEC); LL/APL limit the positions; a simple current
  model (peak LPC, continuous LCC) limits the acceleration and sets the OST current bit;
* optional delay of ``10 / baud`` s per character each way, and a line-speed check: a host that
  opened the port at another baud gets noise, as a real drive would give it;
* faults to inject: ``mute`` (executes, never answers; ``mute_from = "V"``: from the first ``V``
  on, e.g. a drive that dies at the stop), ``garbage`` (noise around answers),
  ``overtemperature`` (error answers, OST bit 7, power stage off), ``blocked`` (the motor cannot
  move: following error), :meth:`DriveEmulator.unplug` (the port vanishes).

State is inspectable: :attr:`EmulatedDrive.position_counts` and friends, and
:attr:`DriveEmulator.log`, every command with its monotonic timestamp and answers.

``riskspace drives-emulator`` (:func:`emulator_main`) prints the device paths and writes a
matching drives file.
"""

from __future__ import annotations

import argparse
import heapq
import math
import os
import random
import re
import select
import signal
import sys
import termios
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from app.drives.protocol import BAUD_RATES, BITS_PER_BYTE, XOFF, XON

ERR_UNKNOWN = "Unknown command!"
ERR_INVALID = "Invalid parameter!"
ERR_NOT_AVAILABLE = "Command not available!"
ERR_OVERTEMP = "Overtemperature!"
EEPROM_DONE = "EEPROM writing done"
INT32 = 2**31 - 1
# commands a real MCDC knows that the emulator does not model
NOT_MODELLED = frozenset({"PROGSEQ", "ENPROG", "DIPROG", "CONTMOD", "STEPMOD", "APCMOD", "ENCMOD", "HALLSPEED", "SOR",
                          "GEARMOD", "VOLTMOD", "IXRMOD", "CORRIDOR", "POR", "I", "PP", "PD", "CI"})
_LINE_RE = re.compile(r"(\d*)([A-Z]+)(.*)")
_ARG_RE = re.compile(r"[-+]?\d+")
_NOISE = bytes(b for b in range(256) if b not in (0x0A, 0x0D, XON, XOFF) and not 0x20 <= b <= 0x7E)


@dataclass
class LogEntry:
    """One command line the emulator received (``t`` is time.monotonic at execution)."""

    t: float
    port: int
    text: str  # as received, without <CR>
    node: int | None  # the node number in the command (None: broadcast)
    cmd: str | None
    arg: int | None
    answers: tuple[str, ...]  # what was sent back (one per answering drive)
    drives: tuple[int, ...]  # addresses of the drives that executed it


class EmulatedDrive:
    """One MCDC 3006 S: its settings, its motion state, its faults. Positions in counts,
    velocities in counts/s internally; the protocol speaks rpm and 1/s^2."""

    def __init__(self, address: int = 0, *, encres: int = 2048, position_counts: float = 0.0, answer_mode: int = 1,
                 sp_rpm: int = 3000, ac: int = 500, dec: int = 500, peak_current_ma: int = 6000,
                 cont_current_ma: int = 2000, name: str | None = None):
        self.address = int(address)
        self.name = name or f"node{address}"
        self.encres = int(encres)
        self.answer_mode = int(answer_mode)
        self.sp_rpm, self.ac, self.dec = int(sp_rpm), int(ac), int(dec)
        self.peak_current_ma, self.cont_current_ma = int(peak_current_ma), int(cont_current_ma)
        self.lower_limit, self.upper_limit = -1_800_000_000, 1_800_000_000
        self.limits_active = False
        self.pos = float(position_counts)
        self.vel = 0.0  # counts/s
        self.target = int(round(position_counts))  # loaded by LA/LR, used by M
        self.active_target = self.target  # what the profile runs to
        self.v_target = 0.0  # counts/s, velocity mode
        self.mode = "position"
        self.enabled = False
        self.current_ma = 0.0
        self.current_limiting = False
        self._i2t = 0.0
        self.notify_pending = False
        self.baud = 115200
        # faults
        self.mute = False
        self.mute_from: str | None = None  # goes mute on receiving this command (e.g. "V": dies at the stop)
        self.garbage = False
        self.overtemperature = False
        self.overvoltage = False
        self.blocked = False
        self.port: "EmulatedPort | None" = None
        self.trace: list | None = None  # set to [] to record (t, position_counts, velocity counts/s) every physics step
        self.arrived_t: float | None = None  # physics time the last profile reached its target
        self.command_t: float | None = None  # time the last M or V was executed

    # -- units
    @property
    def position_counts(self) -> int:
        return int(round(self.pos))

    @property
    def velocity_rpm(self) -> float:
        return self.vel * 60.0 / self.encres

    def _vmax(self) -> float:
        return self.sp_rpm / 60.0 * self.encres

    # -- physics
    def step(self, dt: float, t: float | None = None):
        """Advance the motor by ``dt`` seconds to time ``t`` (called at ~1 kHz)."""
        self._step(dt, t)
        if self.trace is not None:
            self.trace.append((t, self.pos, self.vel))

    def _step(self, dt: float, t: float | None):
        if not self.enabled or self.overtemperature:
            self.vel = 0.0
            self.current_ma = 0.0
            self.current_limiting = False
            return
        if self.blocked:  # powered, but the shaft cannot turn
            self.vel = 0.0
            self.current_ma = float(self.peak_current_ma)
            self.current_limiting = True
            return
        vmax = self._vmax()
        acc, dec = self.ac * self.encres, self.dec * self.encres
        if self.mode == "velocity":
            v_des = max(-vmax, min(vmax, self.v_target))
            d = None
        else:
            d = self.active_target - self.pos
            if abs(d) < 0.5 and abs(self.vel) <= dec * dt:
                self.pos, self.vel = float(self.active_target), 0.0
                self.current_ma = 50.0
                self.current_limiting = False
                self._arrived(t)
                return
            v_des = math.copysign(min(vmax, math.sqrt(2.0 * dec * abs(d))), d)
        speeding_up = abs(v_des) > abs(self.vel) and v_des * self.vel >= 0
        rate = acc if speeding_up else dec
        # current model: I = I0 + k_a |accel| + k_v |speed|, limited by LPC (LCC once hot)
        k_a, k_v, i0 = 2.0, 0.1, 50.0  # mA per motor rev/s^2, mA per rpm, mA
        limit = self.cont_current_ma if self._i2t > self.cont_current_ma**2 else self.peak_current_ma
        speed_ma = i0 + k_v * abs(self.velocity_rpm)
        want = abs(v_des - self.vel) / dt
        accel = min(rate, want)
        demand = speed_ma + k_a * accel / self.encres
        self.current_limiting = demand > limit
        if self.current_limiting:
            accel = max(0.0, (limit - speed_ma) / k_a * self.encres)
            demand = max(limit, speed_ma)
        self.current_ma = demand
        self._i2t = max(0.0, self._i2t + (demand**2 - self.cont_current_ma**2) * dt)
        dv = v_des - self.vel
        self.vel += math.copysign(min(abs(dv), accel * dt), dv)
        new = self.pos + self.vel * dt
        if d is not None and (self.active_target - new) * d < 0 and abs(self.vel) <= 2 * dec * dt:
            new, self.vel = float(self.active_target), 0.0  # landed within a step
        if self.limits_active:
            if new < self.lower_limit:
                new, self.vel = float(self.lower_limit), max(0.0, self.vel)
            elif new > self.upper_limit:
                new, self.vel = float(self.upper_limit), min(0.0, self.vel)
        self.pos = new
        if d is not None and self.pos == self.active_target and self.vel == 0.0:
            self._arrived(t)

    def _arrived(self, t: float | None):
        if self.arrived_t is None:
            self.arrived_t = t
        if self.notify_pending:
            self.notify_pending = False
            if self.answer_mode >= 1 and self.port is not None:
                self.port.send_async(self, "p")

    @property
    def position_attained(self) -> bool:
        return self.mode == "position" and abs(self.pos - self.active_target) < 1.0 and self.vel == 0.0

    def ost(self) -> int:
        bits = (self.current_limiting << 4) | (self.overvoltage << 6) | (self.overtemperature << 7) | (self.position_attained << 16)
        return int(bits)

    def gst(self) -> str:
        f = [self.mode == "position", False, False, self.enabled and not self.overtemperature, self.position_attained, False, False]
        return "".join("1" if x else "0" for x in f)

    # -- commands
    def execute(self, cmd: str, arg: int | None) -> str | None:
        """Run one parsed command; the answer line (without CR LF) or None for no answer."""
        ok = "OK" if self.answer_mode == 2 else None
        spec = _COMMANDS.get(cmd)
        if spec is None:
            return ERR_NOT_AVAILABLE if cmd in NOT_MODELLED else ERR_UNKNOWN
        rule, lo, hi = spec
        if rule == "none" and arg is not None:
            return ERR_INVALID
        if rule == "req" and arg is None:
            return ERR_INVALID
        if arg is not None and lo is not None and not lo <= arg <= hi:
            return ERR_INVALID
        if self.overtemperature and cmd in ("EN", "M", "V", "LA", "LR", "HO"):
            return ERR_OVERTEMP
        q = _QUERIES.get(cmd)
        if q is not None:
            return q(self)
        if cmd == "EN":
            self.enabled = True
            self.vel = 0.0
        elif cmd == "DI":
            self.enabled = False
            self.vel = 0.0
        elif cmd == "LA":
            self.target = arg
        elif cmd == "LR":
            self.target = int(self.target + arg)
        elif cmd == "M":
            self.command_t, self.arrived_t = time.monotonic(), None
            tgt = self.target
            if self.limits_active:
                tgt = max(self.lower_limit, min(self.upper_limit, tgt))
            if self.mode != "position":
                self.mode = "position"
            self.active_target = tgt
        elif cmd == "V":
            self.command_t = time.monotonic()
            self.mode = "velocity"
            self.v_target = arg / 60.0 * self.encres
        elif cmd == "HO":
            self.pos = float(arg or 0)
            self.target = self.active_target = int(self.pos)
        elif cmd == "NP":
            self.notify_pending = True
        elif cmd == "SP":
            self.sp_rpm = arg
        elif cmd == "AC":
            self.ac = arg
        elif cmd == "DEC":
            self.dec = arg
        elif cmd == "LL":
            if arg == 0:
                return ERR_INVALID
            if arg > 0:
                self.upper_limit = arg
            else:
                self.lower_limit = arg
        elif cmd == "APL":
            if arg not in (0, 1):
                return ERR_INVALID
            self.limits_active = bool(arg)
        elif cmd == "LPC":
            self.peak_current_ma = arg
        elif cmd == "LCC":
            self.cont_current_ma = arg
        elif cmd == "ANSW":
            self.answer_mode = arg
            ok = "OK" if arg == 2 else None
        elif cmd == "NODEADR":
            self.address = arg
        elif cmd == "BAUD":
            if arg not in BAUD_RATES:
                return ERR_INVALID
            self.baud = arg
        elif cmd == "ENCRES":
            self.encres = arg
        elif cmd in ("EEPSAV", "SAVE"):
            return EEPROM_DONE
        return ok

    def state(self) -> dict:
        return {"address": self.address, "name": self.name, "position_counts": self.position_counts, "velocity_rpm": self.velocity_rpm,
                "target": self.target, "active_target": self.active_target, "mode": self.mode, "enabled": self.enabled,
                "answer_mode": self.answer_mode, "sp_rpm": self.sp_rpm, "ac": self.ac, "dec": self.dec,
                "limits": [self.lower_limit, self.upper_limit], "limits_active": self.limits_active,
                "peak_current_ma": self.peak_current_ma, "cont_current_ma": self.cont_current_ma, "current_ma": self.current_ma,
                "ost": self.ost(), "faults": {"mute": self.mute, "mute_from": self.mute_from, "garbage": self.garbage, "overtemperature": self.overtemperature,
                                              "blocked": self.blocked}}


# command -> (argument rule, min, max); rule: none | req | opt
_COMMANDS: dict[str, tuple[str, int | None, int | None]] = {
    "EN": ("none", None, None), "DI": ("none", None, None), "M": ("none", None, None),
    "LA": ("req", -INT32, INT32), "LR": ("req", -INT32, INT32), "V": ("req", -30000, 30000),
    "HO": ("opt", -INT32, INT32), "NP": ("opt", -INT32, INT32),
    "SP": ("req", 0, 30000), "AC": ("req", 1, 30000), "DEC": ("req", 1, 30000), "LL": ("req", -INT32, INT32),
    "APL": ("req", 0, 1), "LPC": ("req", 0, 12000), "LCC": ("req", 0, 12000), "ANSW": ("req", 0, 2),
    "NODEADR": ("req", 0, 255), "BAUD": ("req", 600, 115200), "ENCRES": ("req", 1, 65535),
    "EEPSAV": ("none", None, None), "SAVE": ("none", None, None),
}
_QUERIES = {
    "POS": lambda d: str(d.position_counts), "TPOS": lambda d: str(d.target), "GN": lambda d: str(int(round(d.velocity_rpm))),
    "GV": lambda d: str(int(round(d.v_target * 60.0 / d.encres))), "GRC": lambda d: str(int(round(d.current_ma))),
    "GCL": lambda d: str(d.cont_current_ma if d._i2t > d.cont_current_ma**2 else d.peak_current_ma),
    "GSP": lambda d: str(d.sp_rpm), "GAC": lambda d: str(d.ac), "GDEC": lambda d: str(d.dec),
    "GPL": lambda d: str(d.upper_limit), "GNL": lambda d: str(d.lower_limit), "GCC": lambda d: str(d.cont_current_ma),
    "GPC": lambda d: str(d.peak_current_ma), "OST": lambda d: str(d.ost()), "GST": lambda d: d.gst(),
    "GFS": lambda d: f"{int(d.overtemperature)}{int(d.current_limiting)}0{int(d.overvoltage)}",
    "GNODEADR": lambda d: str(d.address), "GENCRES": lambda d: str(d.encres), "VER": lambda d: "Version 3.0 (riskspace emulator)",
    "GTYP": lambda d: "MCDC 3006 S", "GSER": lambda d: str(3006000 + d.address), "TEM": lambda d: "95" if d.overtemperature else "35",
}
for _q in _QUERIES:
    _COMMANDS.setdefault(_q, ("none", None, None))


class EmulatedPort:
    """One pseudo-terminal and the drives wired to it. The emulator's I/O thread serves it."""

    def __init__(self, index: int, drives: list[EmulatedDrive], baud: int, emulator: "DriveEmulator", char_delay: bool):
        self.index = index
        self.drives = drives
        self.baud = int(baud)
        self.char_delay = char_delay
        self.emulator = emulator
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.check_line_speed = True
        self.unplugged = False
        self._rx = bytearray()
        self._async: deque = deque()
        self._rx_wire_t = 0.0  # when the last received byte is off the wire
        self._tx_wire_t = 0.0  # when the last sent byte is off the wire
        for d in drives:
            d.port = self
            d.baud = self.baud

    @property
    def char_time_s(self) -> float:
        return BITS_PER_BYTE / self.baud

    def _host_speed_ok(self) -> bool:
        if not self.check_line_speed:
            return True
        try:
            speed = termios.tcgetattr(self.slave)[5]
        except termios.error:
            return True
        want = getattr(termios, f"B{self.baud}", None)
        return want is None or speed == want

    def write_now(self, data: bytes):
        if self.unplugged or not data:
            return
        try:
            os.write(self.master, data)
        except OSError:
            pass

    def transmit(self, data: bytes):
        """Send towards the host, at the line speed when ``char_delay``."""
        if not self.char_delay:
            self.write_now(data)
            return
        now = time.monotonic()
        self._tx_wire_t = max(now, self._tx_wire_t) + len(data) * self.char_time_s
        self.emulator._schedule(self._tx_wire_t, self.write_now, data)

    def send_async(self, drive: EmulatedDrive, text: str):
        """Queue an asynchronous notification (called from the physics thread)."""
        self._async.append(text.encode() + b"\r\n")
        self.emulator._wake()

    def send_noise(self, n: int = 8, terminate: bool = False):
        """Inject ``n`` bytes of line noise (optionally ended by CR LF) towards the host."""
        self.transmit(bytes(random.choice(_NOISE) for _ in range(n)) + (b"\r\n" if terminate else b""))

    def on_readable(self):
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return
        if not data:
            return
        now = time.monotonic()
        if not self._host_speed_ok():  # the host opened the port at another baud: noise both ways
            self._rx.clear()
            self.send_noise(max(1, len(data) // 2))
            return
        self._rx += data
        while b"\r" in self._rx:
            i = self._rx.index(b"\r")
            raw = bytes(self._rx[:i])
            del self._rx[: i + 1]
            if self.char_delay:  # executed once its last bit is on the wire
                self._rx_wire_t = max(now, self._rx_wire_t) + (len(raw) + 1) * self.char_time_s
                self.emulator._schedule(self._rx_wire_t, self.handle, raw)
            else:
                self.handle(raw)

    def flush_async(self):
        while self._async:
            self.transmit(self._async.popleft())

    def handle(self, raw: bytes):
        """Execute one received command line and send the answer(s)."""
        text = raw.decode("ascii", "replace").replace("\n", "").replace(" ", "").replace("\t", "")
        if not text or self.unplugged:
            return
        em = self.emulator
        m = _LINE_RE.fullmatch(text.upper())
        node = int(m.group(1)) if m and m.group(1) else None
        with em.lock:
            em._advance(time.monotonic())  # the motors are where they are now when the command lands
            responders = [d for d in self.drives if node is None or d.address == node]
            answers: list[tuple[EmulatedDrive, str]] = []
            cmd = arg = None
            for d in responders:
                if m is None:
                    ans = ERR_UNKNOWN
                else:
                    cmd, rest = m.group(2), m.group(3)
                    if rest == "":
                        arg = None
                        ans = d.execute(cmd, None)
                    elif _ARG_RE.fullmatch(rest):
                        arg = int(rest)
                        ans = d.execute(cmd, arg)
                    else:
                        ans = ERR_INVALID
                if d.mute_from is not None and cmd == d.mute_from.upper():
                    d.mute = True
                if ans is not None and not d.mute:
                    answers.append((d, ans))
            em._log(LogEntry(time.monotonic(), self.index, raw.decode("ascii", "replace"), node, cmd, arg,
                             tuple(a for _, a in answers), tuple(d.address for d in responders)))
        if not answers:
            return
        if len(answers) > 1:  # several drives talk at once: the host receives a jumble
            streams = [a.encode() + b"\r\n" for _, a in answers]
            out = bytearray()
            for i in range(max(map(len, streams))):
                mix = 0
                for st in streams:
                    if i < len(st):
                        mix |= st[i]
                out.append(mix | 0x80)
            self.transmit(bytes(out) + b"\r\n")
            return
        d, ans = answers[0]
        payload = ans.encode() + b"\r\n"
        if d.garbage:
            noise = bytes(random.choice(_NOISE) for _ in range(random.randint(1, 6)))
            payload = bytes(random.choice(_NOISE) for _ in range(3)) + b"\r\n" + noise + payload
        self.transmit(payload)

    def close(self):
        self.unplugged = True
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@dataclass
class PortSpec:
    """Layout of one emulated port: its line speed and its drives."""

    drives: list[EmulatedDrive]
    baud: int = 115200


@dataclass
class _JointMap:
    joint: str
    port: int
    drive: EmulatedDrive
    node: int | None
    counts_per_rad: float
    encres: int
    gear_ratio: float
    offset_counts: int = 0
    sign: int = 1


class DriveEmulator:
    """Several emulated ports. ``DriveEmulator([PortSpec([...]), ...])``, or
    :meth:`for_joints` for the arm's six joints with a matching drives file."""

    def __init__(self, ports: list[PortSpec], *, char_delay: bool = False, physics_hz: float = 1000.0, log_size: int = 200_000,
                 realtime: bool = True):
        self.lock = threading.RLock()
        self.log: deque[LogEntry] = deque(maxlen=log_size)
        self._log_lock = threading.Lock()
        self.ports = [EmulatedPort(i, list(p.drives), p.baud, self, char_delay) for i, p in enumerate(ports)]
        self.physics_hz = physics_hz
        self.joints: dict[str, _JointMap] = {}
        self._stop = threading.Event()
        self._physics: threading.Thread | None = None
        self._io: threading.Thread | None = None
        self._timers: list = []  # heap of (due, seq, fn, arg), run by the I/O thread
        self._timer_seq = 0
        self._timer_lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self.physics_steps = 0
        self._phys_t: float | None = None
        self.realtime = realtime  # the drives are hardware: their threads ask for SCHED_FIFO (if permitted)
        self.priority: str | None = None

    # -- construction for the arm
    @classmethod
    def for_joints(cls, joints=None, *, drives_per_port: int = 1, baud: int = 115200, encres: int = 2048, gear_ratio: float = 66.0,
                   q0_rad=None, answer_mode: int = 1, char_delay: bool = False, sp_rpm: int = 3000, ac: int = 500, dec: int = 500,
                   **kw) -> "DriveEmulator":
        """One drive per joint (default: the NTU arm's six), ``drives_per_port`` per line (nodes
        1..n when shared, no node when alone), each at ``q0_rad`` [rad] (default 0)."""
        if joints is None:
            from app.robot.dh import load_dh

            joints = [j.name for j in load_dh().joints]
        joints = list(joints)
        cpr = encres * gear_ratio / (2 * math.pi)
        q0 = [0.0] * len(joints) if q0_rad is None else [float(x) for x in q0_rad]
        specs, maps = [], []
        for start in range(0, len(joints), drives_per_port):
            names = joints[start : start + drives_per_port]
            shared = len(names) > 1
            drives = []
            for k, name in enumerate(names):
                j = start + k
                node = k + 1 if shared else None
                d = EmulatedDrive(node or 0, encres=encres, position_counts=round(cpr * q0[j]), answer_mode=answer_mode,
                                  sp_rpm=sp_rpm, ac=ac, dec=dec, name=name, **kw)
                drives.append(d)
                maps.append(_JointMap(name, len(specs), d, node, cpr, encres, gear_ratio))
            specs.append(PortSpec(drives, baud))
        emu = cls(specs, char_delay=char_delay)
        emu.joints = {m.joint: m for m in maps}
        return emu

    def config_dict(self, stream: dict | None = None, **drive_overrides) -> dict:
        """A drives-file dict matching this emulator (needs :meth:`for_joints`). Keyword
        overrides apply to every drive; ``stream`` is the [stream] table."""
        drives = []
        for m in self.joints.values():
            d = {"joint": m.joint, "port": self.ports[m.port].path, "baud": self.ports[m.port].baud, "encres": m.encres,
                 "gear_ratio": m.gear_ratio, "offset_counts": m.offset_counts, "sign": m.sign}
            if m.node is not None:
                d["node"] = m.node
            d.update(drive_overrides)
            drives.append(d)
        out = {"drive": drives}
        if stream:
            out["stream"] = dict(stream)
        return out

    def write_config(self, path, stream: dict | None = None, **drive_overrides) -> Path:
        import tomli_w

        path = Path(path)
        text = "# drives file written by `riskspace drives-emulator` for its pseudo-terminals\n"
        path.write_text(text + tomli_w.dumps(self.config_dict(stream, **drive_overrides)))
        return path

    # -- access
    @property
    def paths(self) -> list[str]:
        return [p.path for p in self.ports]

    def drive(self, joint_or_port, node: int | None = None) -> EmulatedDrive:
        """A drive by joint name, or by port index (and node address on a shared port)."""
        if isinstance(joint_or_port, str):
            return self.joints[joint_or_port].drive
        port = self.ports[joint_or_port]
        if node is None:
            return port.drives[0]
        return next(d for d in port.drives if d.address == node)

    def port_of(self, joint: str) -> EmulatedPort:
        return self.ports[self.joints[joint].port]

    def joint_rad(self, joint: str) -> float:
        m = self.joints[joint]
        return (m.drive.pos - m.offset_counts) * m.sign / m.counts_per_rad

    def entries(self, joint: str | None = None, cmd: str | None = None, since: float | None = None) -> list[LogEntry]:
        """Log entries, optionally of one joint's drive, one command, after a time."""
        with self._log_lock:
            items = list(self.log)
        if joint is not None:
            m = self.joints[joint]
            items = [e for e in items if e.port == m.port and m.drive.address in e.drives]
        if cmd is not None:
            items = [e for e in items if e.cmd == cmd.upper()]
        if since is not None:
            items = [e for e in items if e.t >= since]
        return items

    def _log(self, entry: LogEntry):
        with self._log_lock:
            self.log.append(entry)

    def clear_log(self):
        with self._log_lock:
            self.log.clear()

    # -- faults
    def unplug(self, port_index: int):
        """The port vanishes (USB adapter pulled): the host's next read or write fails."""
        with self.lock:
            self.ports[port_index].close()
        self._wake()

    # -- lifecycle
    def start(self) -> "DriveEmulator":
        self._io = threading.Thread(target=self._run_io, name="mcdc-emu-io", daemon=True)
        self._io.start()
        self._physics = threading.Thread(target=self._run_physics, name="mcdc-emu-physics", daemon=True)
        self._physics.start()
        return self

    def _wake(self):
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _schedule(self, due: float, fn, arg):
        with self._timer_lock:
            self._timer_seq += 1
            heapq.heappush(self._timers, (due, self._timer_seq, fn, arg))

    def _run_io(self):
        """Every port in one thread: no GIL hand-over between port threads on each command."""
        self.priority = _realtime_thread() if self.realtime else "normal"
        while not self._stop.is_set():
            fds = {p.master: p for p in self.ports if not p.unplugged}
            with self._timer_lock:
                due = self._timers[0][0] if self._timers else None
            timeout = 0.2 if due is None else max(0.0, min(0.2, due - time.monotonic()))
            try:
                r, _, _ = select.select([*fds, self._wake_r], [], [], timeout)
            except (OSError, ValueError):  # a port closed under us: rebuild the set
                continue
            if self._wake_r in r:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
            for fd in r:
                p = fds.get(fd)
                if p is not None and not p.unplugged:
                    p.on_readable()
            for p in self.ports:
                if p._async and not p.unplugged:
                    p.flush_async()
            now = time.monotonic()
            while True:
                with self._timer_lock:
                    if not self._timers or self._timers[0][0] > now:
                        break
                    _, _, fn, arg = heapq.heappop(self._timers)
                fn(arg)

    def _advance(self, now: float):
        """Integrate every motor from the last physics time to ``now`` in steps of at most
        1 / physics_hz (caller holds the lock). Run by the physics thread at ~1 kHz, and before
        every command, so a command takes effect at the moment it is executed."""
        if self._phys_t is None:
            self._phys_t = now
            return
        elapsed = now - self._phys_t
        if elapsed <= 0:
            return
        if elapsed > 0.5:  # a very long stall: do not replay it
            self._phys_t, elapsed = now - 0.5, 0.5
        n = max(1, math.ceil(elapsed * self.physics_hz - 1e-9))
        h, t0 = elapsed / n, self._phys_t
        drives = [d for p in self.ports for d in p.drives]
        for i in range(n):
            t = t0 + (i + 1) * h
            for d in drives:
                d.step(h, t)
        self._phys_t = now
        self.physics_steps += n

    def _run_physics(self):
        if self.realtime:
            _realtime_thread()
        dt = 1.0 / self.physics_hz
        while not self._stop.is_set():
            time.sleep(dt)
            with self.lock:
                self._advance(time.monotonic())

    def close(self):
        self._stop.set()
        self._wake()
        for t in (self._physics, self._io):
            if t is not None:
                t.join(1.0)
        for p in self.ports:
            if not p.unplugged:
                p.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def _realtime_thread() -> str:
    """SCHED_FIFO for the calling thread (Linux: per thread), above the engine and the streamer
    (priority 10): emulated hardware must not wait for the host it emulates the drives of."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        return "SCHED_FIFO"
    except (AttributeError, OSError, PermissionError):
        return "normal"


# ---------------------------------------------------------------------------------- entry point
def emulator_main(argv=None) -> int:
    """``riskspace drives-emulator``: emulated drives on pseudo-terminals until Ctrl-C."""
    ap = argparse.ArgumentParser(prog="riskspace drives-emulator",
                                 description="Emulate FAULHABER MCDC 3006 S drives for the arm's joints on pseudo-terminals "
                                             "and write a matching drives file (riskspace serve --drives FILE).")
    ap.add_argument("--out", default="drives.toml", help="drives file to write (default drives.toml)")
    ap.add_argument("--drives-per-port", type=int, default=1, help="drives sharing one line (node numbers 1..n); default 1")
    ap.add_argument("--baud", type=int, default=115200, choices=BAUD_RATES, help="line speed (default 115200)")
    ap.add_argument("--encres", type=int, default=2048, help="encoder counts per motor revolution (default 2048)")
    ap.add_argument("--gear-ratio", type=float, default=66.0, help="gearbox ratio (default 66)")
    ap.add_argument("--answer-mode", type=int, default=2, choices=(1, 2), help="[stream] answer_mode written to the file (default 2)")
    ap.add_argument("--q0", type=float, nargs="*", help="initial joint angles [rad] (default all 0)")
    ap.add_argument("--no-char-delay", action="store_true", help="answer instantly instead of at the line speed")
    args = ap.parse_args(argv)
    if args.drives_per_port < 1:
        ap.error("--drives-per-port must be >= 1")
    emu = DriveEmulator.for_joints(drives_per_port=args.drives_per_port, baud=args.baud, encres=args.encres,
                                   gear_ratio=args.gear_ratio, q0_rad=args.q0 or None, char_delay=not args.no_char_delay)
    stop = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    emu.start()
    try:
        out = emu.write_config(args.out, stream={"answer_mode": args.answer_mode})
        print(f"emulated MCDC 3006 S drives ({args.baud} baud, {args.drives_per_port} per port, ENCRES {args.encres}, gear {args.gear_ratio:g}):")
        for m in emu.joints.values():
            node = f"node {m.node}" if m.node is not None else "no node"
            print(f"  {m.joint:<15} {emu.ports[m.port].path:<14} {node}")
        print(f"wrote {out}: riskspace serve --drives {out}")
        print("Ctrl-C to stop", flush=True)
        while not stop.is_set():
            # sleep without waking: a main thread that woke up periodically would take the GIL at
            # normal priority and could be preempted holding it, stalling the real-time I/O thread
            if in_main and hasattr(signal, "pause"):
                signal.pause()
            else:
                stop.wait(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    return 0


if __name__ == "__main__":
    sys.exit(emulator_main(sys.argv[1:]))
