"""One emulated MCDC 3006 S: its settings, its motion (a trapezoidal profile or a velocity, at
~1 kHz), a simple current model, its status words and the faults a test can inject.

Positions in counts, velocities in counts/s internally; the protocol speaks rpm and 1/s^2. The
commands that change this state are executed by :mod:`.interpreter`.
"""

from __future__ import annotations

import math

from app.drives.protocol.status import OperationStatus, encode_gst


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
        self.port = None  # the EmulatedPort it is wired to (sends its asynchronous "p")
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
        return OperationStatus.encode(current_limiting=self.current_limiting, overvoltage=self.overvoltage,
                                      overtemperature=self.overtemperature, position_attained=self.position_attained)

    def gst(self) -> str:
        return encode_gst(position_control=self.mode == "position", enabled=self.enabled and not self.overtemperature,
                          target_reached=self.position_attained)

    def state(self) -> dict:
        return {"address": self.address, "name": self.name, "position_counts": self.position_counts, "velocity_rpm": self.velocity_rpm,
                "target": self.target, "active_target": self.active_target, "mode": self.mode, "enabled": self.enabled,
                "answer_mode": self.answer_mode, "sp_rpm": self.sp_rpm, "ac": self.ac, "dec": self.dec,
                "limits": [self.lower_limit, self.upper_limit], "limits_active": self.limits_active,
                "peak_current_ma": self.peak_current_ma, "cont_current_ma": self.cont_current_ma, "current_ma": self.current_ma,
                "ost": self.ost(), "faults": {"mute": self.mute, "mute_from": self.mute_from, "garbage": self.garbage, "overtemperature": self.overtemperature,
                                              "blocked": self.blocked}}
