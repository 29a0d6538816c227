"""The tunable parameters: one table, one validation path for the API, the UI, replay ``--set``
and the CLI (DESIGN: "every change goes through the same validated path").

Each parameter has a type, a range or choices, a default (the paper's §4.3 values) and a unit.
:func:`apply_changes` validates a whole change set and returns the new values, or raises
:class:`~app.errors.ParamError` naming the first bad field — all or nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.control.cbf import CBF_RANGES, CBFParams
from app.control.impedance import VICParams
from app.control.ssm import HUMAN_SPEEDS, SSMParams
from app.errors import ParamError
from app.ranges import RANGES
from app.risk.shaping import PHI_PRESETS, PSI_PRESETS
from app.risk.space import RiskParams

CONTROLLERS = ("vic", "tj", "vl", "cbf")
#: parameters refused while the drives are armed (a switch would move the real arm hard); the
#: engine enforces it (app.runtime.engine), the UI says so before asking
ARMED_REFUSED_PARAMS = ("task", "controller")
TASKS = ("triangle", "hold")


@dataclass(frozen=True)
class Spec:
    kind: str  # float | bool | choice
    default: object
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()
    unit: str = ""
    help: str = ""
    log: bool = False  # a logarithmic slider suits it


SPECS: dict[str, Spec] = {
    "controller": Spec("choice", "vic", choices=CONTROLLERS, help="vic: the paper's law (22); tj: transpose-Jacobian (34); vl: velocity level (35); cbf: control-barrier QP safety filter (pink + daqp; not in the paper)"),
    "task": Spec("choice", "triangle", choices=TASKS, help="triangle: Exp. 1 Cartesian impedance on a triangle; hold: joint impedance at the home pose"),
    "sigma_thre": Spec("float", 0.01, *RANGES["sigma_thre"].tune, unit="", log=True, help="boundary-layer thickness on the singular values of J (21); paper 0.01"),
    "k_r": Spec("float", 400.0, *RANGES["k_r"].tune, unit="1/s^2", log=True,
                help="risk stiffness (16); default 400 (20 rad/s, critically damped with b_r = 40: a 2 m/s jab is kept out of half the buffer, README Safety); the paper's §4.3: 100"),
    "b_r": Spec("float", 40.0, *RANGES["b_r"].tune, unit="1/s", log=True, help="risk damping (16); default 40 (critically damped with k_r = 400); the paper's §4.3: 20"),
    "dbar_C_m": Spec("float", 0.25, *RANGES["dbar_C_m"].tune, unit="m", help="buffer around people, d_C (5); paper 0.25 m"),
    "dbar_self_m": Spec("float", 0.05, *RANGES["dbar_self_m"].tune, unit="m", help="buffer between the arm's own links"),
    "dbar_J_deg": Spec("float", 10.0, *RANGES["dbar_J_rad"].tune, unit="deg", help="buffer before each joint limit, d_J (5); paper 10 deg"),
    "phi": Spec("choice", "paper", choices=PHI_PRESETS, help="risk transform (3): paper r^3/3 (phi(1) = 1/3) or cubic r^3 (meets (4))"),
    "psi": Spec("choice", "linear", choices=PSI_PRESETS, help="boundary-layer filter (21): linear or smooth"),
    "qd_thre_rad_s": Spec("float", 10.0, *RANGES["qd_thre_rad_s"].tune, unit="rad/s", help="speed above which damping grows (33); paper 10 rad/s"),
    "obstacle_velocity": Spec("bool", True, help="include the person's velocity in rd_+ (paper §3.2 extension)"),
    "K_x": Spec("float", 50.0, 0.0, 1e4, unit="1/s^2",
                help="Cartesian task stiffness; default 50 (7.1 rad/s: back on the task within 1 s after a person leaves, README Tracking); the paper's Exp. 1 / sim3: 10"),
    "B_x": Spec("float", 14.1421, 0.01, 1e3, unit="1/s", help="Cartesian task damping; default 14.1421 (critically damped with K_x = 50); the paper's: 6.3246 (with K_x = 10)"),
    "task_lead_in_s": Spec("float", 1.5, 0.0, 10.0, unit="s",
                           help="triangle: the reference starts at the home tool point and blends onto the triangle over this time (quintic, app.control.trajectory.LeadIn); 0: the bare triangle, whose first vertex is 11.5 cm from the tool"),
    "W_ori": Spec("float", 0.0, 0.0, 1.0, unit="",
                  help="triangle: weight of the orientation (pure damping) rows against the position rows in the task's damped least squares; 1: the paper's; < 1: position first (a wrist singularity does not stall the tool)"),
    "K_null": Spec("float", 6.25, 0.0, 1e3, unit="1/s^2",
                   help="triangle: joint stiffness toward the home pose in the task's null space (with its damping B_null = 5 1/s: critically damped at 6.25); 0: the paper's (damping only: the posture drifts and does not come back after an avoidance)"),
    "K_q": Spec("float", 25.0, 0.0, 1e4, unit="1/s^2", help="joint task stiffness (task 'hold')"),
    "B_q": Spec("float", 10.0, 0.01, 1e3, unit="1/s", help="joint task damping (task 'hold')"),
    "cbf_alpha": Spec("float", CBFParams.alpha_1_s, *CBF_RANGES["alpha_1_s"].tune, unit="1/s", log=True,
                      help="cbf: barrier gain alpha, the approach rate allowed per metre of clearance above the margin (dh/dt >= -alpha h)"),
    "cbf_margin_m": Spec("float", CBFParams.margin_m, *CBF_RANGES["margin_m"].tune, unit="m",
                         help="cbf: clearance the barrier keeps from people, h = d - margin"),
    "cbf_K": Spec("float", CBFParams.K_1_s, *CBF_RANGES["K_1_s"].tune, unit="1/s", log=True,
                  help="cbf: task velocity gain (tool position error to velocity, with the reference velocity fed forward)"),
    "cbf_rate_hz": Spec("float", CBFParams.rate_hz, *CBF_RANGES["rate_hz"].tune, unit="Hz", log=True,
                        help="cbf: how often the QP is solved; the joint-velocity command is held in between (counted in ticks)"),
    "ssm": Spec("bool", True, help="speed and separation monitoring (ISO/TS 15066 5.5.4): slow the task as the protective separation margin shrinks"),
    "ssm_reaction_s": Spec("float", 0.1, *RANGES["reaction_s"].tune, unit="s", help="SSM: reaction time T_r (sensor frame + filter + loop)"),
    "ssm_uncertainty_m": Spec("float", 0.05, *RANGES["uncertainty_m"].tune, unit="m", help="SSM: C + Z_d + Z_r (intrusion and position uncertainties)"),
    "ssm_band_m": Spec("float", 0.15, *RANGES["band_m"].tune, unit="m", help="SSM: margin over which the task speed goes from full to zero"),
    "ssm_human_speed": Spec("choice", "measured", choices=HUMAN_SPEEDS, help="SSM: v_h from the filtered bone speeds, or ISO 13855's 1.6 m/s"),
}


def defaults() -> dict:
    return {k: s.default for k, s in SPECS.items()}


def validate_one(name: str, value):
    spec = SPECS.get(name)
    if spec is None:
        raise ParamError(name, f"unknown parameter; known: {', '.join(SPECS)}")
    if spec.kind == "bool":
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "on", "off"):
            return value.lower() in ("true", "1", "on")
        raise ParamError(name, f"must be true or false, got {value!r}")
    if spec.kind == "choice":
        if value not in spec.choices:
            raise ParamError(name, f"must be one of {', '.join(spec.choices)}, got {value!r}")
        return value
    if isinstance(value, bool):
        raise ParamError(name, f"must be a number, got {value!r}")
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ParamError(name, f"must be a number, got {value!r}") from None
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ParamError(name, f"must be a finite number, got {value!r}")
    if not (spec.lo <= value <= spec.hi):
        raise ParamError(name, f"must be in [{spec.lo:g}, {spec.hi:g}] {spec.unit}".rstrip() + f", got {value!r}")
    return float(value)


def apply_changes(current: dict, changes: dict) -> dict:
    """Validated copy of ``current`` with ``changes``; raises ParamError (state unchanged)."""
    if not isinstance(changes, dict):
        raise ParamError("body", "must be a JSON object of parameter: value")
    new = dict(current)
    for name, value in changes.items():
        new[name] = validate_one(name, value)
    risk_params(new)  # cross-checks by the owners of the maths
    vic_params(new)
    cbf_params(new)
    ssm_params(new)
    return new


def parse_assignments(items: list[str]) -> dict:
    """``["k_r=200", "phi=cubic"]`` -> a validated change dict (CLI ``--set``)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ParamError(item, "expected name=value")
        k, v = item.split("=", 1)
        out[k.strip()] = validate_one(k.strip(), v.strip())
    return out


def risk_params(p: dict) -> RiskParams:
    return RiskParams(
        dbar_C_m=p["dbar_C_m"], dbar_self_m=p["dbar_self_m"], dbar_J_rad=float(np.deg2rad(p["dbar_J_deg"])),
        phi=p["phi"], obstacle_velocity=p["obstacle_velocity"],
    )


def vic_params(p: dict) -> VICParams:
    return VICParams(k_r=p["k_r"], b_r=p["b_r"], sigma_thre=p["sigma_thre"], psi=p["psi"], qd_thre_rad_s=p["qd_thre_rad_s"])


def cbf_params(p: dict) -> CBFParams:
    return CBFParams(alpha_1_s=p["cbf_alpha"], margin_m=p["cbf_margin_m"], K_1_s=p["cbf_K"], rate_hz=p["cbf_rate_hz"])


def ssm_params(p: dict) -> SSMParams | None:
    """The SSM settings, None when switched off."""
    s = SSMParams(reaction_s=p["ssm_reaction_s"], uncertainty_m=p["ssm_uncertainty_m"], band_m=p["ssm_band_m"],
                  human_speed=p["ssm_human_speed"])
    return s if p["ssm"] else None


def describe() -> dict:
    """JSON description of every parameter (for the API and the UI)."""
    out = {}
    for k, s in SPECS.items():
        d = {"kind": s.kind, "default": s.default, "unit": s.unit, "help": s.help}
        if s.kind == "float":
            d.update(min=s.lo, max=s.hi, log=s.log)
        if s.kind == "choice":
            d["choices"] = list(s.choices)
        out[k] = d
    return out
