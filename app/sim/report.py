"""The run report (DESIGN §5): accumulated tick by tick, cheap enough for every tick.

:class:`RegionCounter` is the one place regions (eq 25) are counted — time in each and switches
between them — for the engine's report and the paper's simulations alike (:func:`region_stats`).
"""

from __future__ import annotations

import math

import numpy as np

from app.control.regions import REGIONS

REPORT_FIELDS = (
    "duration_s", "ticks", "min_distance_m", "collisions", "max_risk_norm", "time_in_region_s",
    "region_switches", "tracking_error_rms_m", "max_tracking_error_m", "max_joint_speed_rad_s",
    "max_joint_accel_rad_s2", "rejected_frames",
    # safety (issue 8; DESIGN §5)
    "max_joint_speed_ratio", "max_joint_accel_ratio", "clearance_below_half_dbar_s", "ssm_violation_s",
    "min_ssm_margin_m", "saturated_ticks", "streamer_clipped_steps",
)


class RegionCounter:
    """Ticks in each region (index into app.control.regions.REGIONS) and switches between them."""

    def __init__(self):
        self.ticks = [0] * len(REGIONS)
        self.switches = 0
        self._last = None

    def add(self, region_index: int) -> None:
        self.ticks[region_index] += 1
        if self._last is not None and region_index != self._last:
            self.switches += 1
        self._last = region_index

    def time_s(self, dt_s: float) -> dict[str, float]:
        return {name: self.ticks[i] * dt_s for i, name in enumerate(REGIONS)}


def region_stats(region_idx, dt_s: float) -> tuple[dict[str, float], int]:
    """Time in each region [s] and the number of switches, of a sampled region sequence."""
    c = RegionCounter()
    for r in np.asarray(region_idx).tolist():
        c.add(int(r))
    return c.time_s(dt_s), c.switches


class ReportAccumulator:
    """``max_joint_speed_ratio``: max over joints and ticks of ``|q̇_i| / q̇_max,i`` of the commanded
    (integrated) state; ``max_joint_accel_ratio`` the same for ``|q̈_i| / q̈_max,i`` (limits: the ones
    the engine enforces, app.control.limits.JointLimits); ``clearance_below_half_dbar_s``: time with
    the closest person nearer than ``0.5 d̄_C``; ``ssm_violation_s``: time with the ISO/TS 15066
    margin ``d - S_p < 0``; ``saturated_ticks``: ticks whose command the output bound cut;
    ``streamer_clipped_steps``: steps the drive streamer had to cut (filled in by who owns the
    drives; 0 without)."""

    def __init__(self, dt_s: float, v_max=None, a_max=None):
        self.dt_s = dt_s
        self.inv_v_max = None if v_max is None else 1.0 / np.asarray(v_max, float)
        self.inv_a_max = None if a_max is None else 1.0 / np.asarray(a_max, float)
        self.reset()

    def reset(self):
        self.ticks = 0
        self.min_distance_m = math.inf
        self.min_self_distance_m = math.inf
        self.collisions = 0
        self._in_contact = False
        self.max_risk_norm = 0.0
        self.regions = RegionCounter()
        self._err2 = 0.0
        self._err_n = 0
        self.max_tracking_error_m = 0.0
        self.max_joint_speed = 0.0
        self.max_joint_accel = 0.0
        self.faults = 0
        self.max_speed_ratio = 0.0
        self.max_accel_ratio = 0.0
        self.below_half_dbar_ticks = 0
        self.ssm_violation_ticks = 0
        self.min_ssm_margin_m = math.inf
        self.saturated_ticks = 0

    def add_safety(self, qd_next: np.ndarray, qdd: np.ndarray, d_obs: float, dbar_C_m: float,
                   ssm_margin_m: float, saturated: bool):
        """The per-tick safety terms: the commanded state against the limits, clearance, SSM."""
        sr = float(np.max(np.abs(qd_next) * self.inv_v_max)) if self.inv_v_max is not None else 0.0
        ar = float(np.max(np.abs(qdd) * self.inv_a_max)) if self.inv_a_max is not None else 0.0
        self.add_safety_measured(sr, ar, d_obs, dbar_C_m, ssm_margin_m, saturated)

    def add_safety_measured(self, speed_ratio: float, accel_ratio: float, d_obs: float, dbar_C_m: float,
                            ssm_margin_m: float, saturated: bool):
        """:meth:`add_safety` with ``max|q̇⁺_i|/q̇_max,i`` and ``max|q̈_i|/q̈_max,i`` already taken
        (app.sim._kernels.closed_loop_tail takes them with the integration step)."""
        if speed_ratio > self.max_speed_ratio:
            self.max_speed_ratio = speed_ratio
        if accel_ratio > self.max_accel_ratio:
            self.max_accel_ratio = accel_ratio
        if d_obs < 0.5 * dbar_C_m:
            self.below_half_dbar_ticks += 1
        if ssm_margin_m < 0.0:
            self.ssm_violation_ticks += 1
        if ssm_margin_m < self.min_ssm_margin_m:
            self.min_ssm_margin_m = ssm_margin_m
        if saturated:
            self.saturated_ticks += 1

    def add(self, region_index: int, summary: tuple, qd: np.ndarray, qdd: np.ndarray, fault: bool = False):
        s = float(np.sqrt(qd @ qd))
        a = float(np.max(np.abs(qdd))) if qdd.size else 0.0
        self.add_measured(region_index, summary, s, a, fault)

    def add_measured(self, region_index: int, summary: tuple, speed: float, accel: float, fault: bool = False):
        """:meth:`add` with ``|q̇|`` and ``max|q̈_i|`` already taken (closed_loop_tail)."""
        d_obs, d_self, rn, err = summary
        self.ticks += 1
        if fault:
            self.faults += 1
        if d_obs < self.min_distance_m:
            self.min_distance_m = d_obs
        if d_self < self.min_self_distance_m:
            self.min_self_distance_m = d_self
        contact = d_obs <= 0.0 or d_self <= 0.0
        if contact and not self._in_contact:
            self.collisions += 1
        self._in_contact = contact
        if rn > self.max_risk_norm:
            self.max_risk_norm = rn
        self.regions.add(region_index)
        if err == err:  # not NaN
            self._err2 += err * err
            self._err_n += 1
            if err > self.max_tracking_error_m:
                self.max_tracking_error_m = err
        if speed > self.max_joint_speed:
            self.max_joint_speed = speed
        if accel > self.max_joint_accel:
            self.max_joint_accel = accel

    def report(self, rejected_frames: int = 0) -> dict:
        def fin(x):
            return float(x) if math.isfinite(x) else None

        return {
            "duration_s": self.ticks * self.dt_s,
            "ticks": self.ticks,
            "min_distance_m": fin(self.min_distance_m),
            "collisions": self.collisions,
            "max_risk_norm": self.max_risk_norm,
            "time_in_region_s": self.regions.time_s(self.dt_s),
            "region_switches": self.regions.switches,
            "tracking_error_rms_m": math.sqrt(self._err2 / self._err_n) if self._err_n else 0.0,
            "max_tracking_error_m": self.max_tracking_error_m,
            "max_joint_speed_rad_s": self.max_joint_speed,
            "max_joint_accel_rad_s2": self.max_joint_accel,
            "rejected_frames": int(rejected_frames),
            "max_joint_speed_ratio": self.max_speed_ratio,
            "max_joint_accel_ratio": self.max_accel_ratio,
            "clearance_below_half_dbar_s": self.below_half_dbar_ticks * self.dt_s,
            "ssm_violation_s": self.ssm_violation_ticks * self.dt_s,
            "min_ssm_margin_m": fin(self.min_ssm_margin_m),
            "saturated_ticks": self.saturated_ticks,
            "streamer_clipped_steps": 0,
            # beyond the contract (extra fields are allowed; the ones above are the contract)
            "min_self_distance_m": fin(self.min_self_distance_m),
            "fault_ticks": self.faults,
        }
