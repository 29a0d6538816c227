"""The emulated drives of the arm: ports wired to joints, their command log, and the drives file
that matches them.

``DriveEmulator([PortSpec([...]), ...])`` lays out ports and drives by hand;
:meth:`DriveEmulator.for_joints` gives the arm's six joints one drive each (``drives_per_port``
per line), and :meth:`DriveEmulator.config_dict` / :meth:`DriveEmulator.write_config` the
drives file for them. :attr:`DriveEmulator.log` holds every command with its monotonic
timestamp and answers; :meth:`DriveEmulator.unplug` makes a port vanish.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from app.drives.emulator.interpreter import LogEntry
from app.drives.emulator.model import EmulatedDrive
from app.drives.emulator.pty_port import EmulatedPort
from app.drives.emulator.scheduler import Scheduler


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
        self.log: deque[LogEntry] = deque(maxlen=log_size)
        self._log_lock = threading.Lock()
        # the drives are hardware: their threads ask for SCHED_FIFO (if permitted)
        self.scheduler = Scheduler(physics_hz, realtime)
        self.lock = self.scheduler.lock
        self.ports = [EmulatedPort(i, list(p.drives), p.baud, self.scheduler, self._log, char_delay) for i, p in enumerate(ports)]
        self.scheduler.ports = self.ports
        self.joints: dict[str, _JointMap] = {}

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
        self.scheduler.wake()

    # -- lifecycle

    # -- lifecycle
    @property
    def physics_steps(self) -> int:
        return self.scheduler.physics_steps

    @property
    def priority(self) -> str | None:
        return self.scheduler.priority

    def start(self) -> "DriveEmulator":
        self.scheduler.start()
        return self

    def close(self):
        self.scheduler.close()
        for p in self.ports:
            if not p.unplugged:
                p.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
