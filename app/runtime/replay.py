"""Replay: re-run the controller on a recording's inputs (``riskspace replay RUN``).

The recorded inputs — skeleton frames, parameter changes, resets and scenario loads — are applied
at the ticks they were applied live, in file order, so with the same parameters the replay gives
the recorded trajectory bit for bit (every ``/state`` sample is compared). ``overrides`` (``--set
name=value``) replace the recorded initial value and every recorded change of those parameters:
"what if k_r had been 200 all along". :func:`what_if` runs both (the recorded parameters and the
overrides) and sets their reports side by side, field by field with the difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.runtime import params as P
from app.runtime.engine import Engine, EngineConfig
from app.runtime.recording import RecordingData, read_recording
from app.skeleton.format import parse_frame


@dataclass
class ReplayResult:
    report: dict
    states_compared: int
    max_state_diff_rad: float  # max |q_replay - q_recorded| over the recorded /state samples
    identical: bool  # every compared sample equal bit for bit
    truncated: bool  # the recording was cut short (crash): replayed up to the cut
    engine: Engine


#: parameters added after recordings existed, with the value that reproduces what a recording
#: made before them did (a recording's params lack them): SSM (issue 8) and the serve task's
#: lead-in, position-first weight and null-space posture, the cbf QP's rate (issue 13). Today's
#: defaults differ.
LEGACY_PARAMS = {"ssm": False, "task_lead_in_s": 0.0, "W_ori": 1.0, "K_null": 0.0,
                 "cbf_rate_hz": 20000.0}  # cbf before its rate: a QP every tick (up to a 20 kHz loop)


def make_engine(rec: RecordingData, overrides: dict | None = None) -> Engine:
    meta = rec.meta
    recorded = dict(meta["params"])
    absent = {k: v for k, v in LEGACY_PARAMS.items() if k not in recorded}  # an older recording
    params = P.apply_changes(P.apply_changes(P.apply_changes(P.defaults(), absent), recorded), overrides or {})
    cfg = EngineConfig(
        rate_hz=meta["rate_hz"], realtime=False, seed=meta.get("seed", 0), scenario=None,
        source=f"replay of {meta.get('source')}", stale_after_s=meta.get("stale_after_s", 0.2),
        T_robot_camera=meta.get("T_robot_camera", meta.get("camera_T_robot")),  # older recordings: the old name
        autostart=True, joint_limits=_limits(meta.get("joint_limits")),
    )
    eng = Engine(cfg, params)
    eng.replaying = True
    eng.simulated_person = meta.get("scenario") is not None
    eng.scenario_name = meta.get("scenario")
    eng.k = int(meta.get("tick", 0))
    eng.q = np.array(meta["q"], float)
    eng.qd = np.array(meta["qd"], float)
    eng.task_phase_s = float(meta.get("task_phase_s", eng.k * eng.dt_s))
    eng._ssm_scale = float(meta.get("ssm_scale", 1.0))
    eng.running = True
    return eng


def _limits(js: dict | None):
    """The limits the recorded run enforced (older recordings: the DH file's)."""
    if not js:
        return None
    return tuple(tuple(js[k]) for k in ("q_min_rad", "q_max_rad", "v_max_rad_s", "a_max_rad_s2"))


def apply_event(eng: Engine, topic: str, m: dict, overrides: dict) -> None:
    """Apply one recorded input (frame, parameter change or command) at the current tick."""
    if topic == "/skeleton":
        # as recorded: the live intake already judged it (no second body-size verdict on replay)
        eng.apply_recorded_frame(parse_frame(m["frame"], check_size=False), m.get("source", "replay"))
    elif topic == "/params":
        changes = {k: v for k, v in m["changes"].items() if k not in overrides}
        if changes:
            eng.params = P.apply_changes(eng.params, changes)
            eng._rebuild_controller()
    elif topic == "/commands":
        action = m["action"]
        if action == "reset":
            eng._reset_state()
        elif action == "scenario":
            eng._reset_state()
            eng._build_human_model()
            eng.scenario_name = m["arg"]
        elif action == "human_reset":
            eng._build_human_model()
        elif action == "sync":  # drives armed: the arm was put at the measured pose
            eng.q = np.asarray(m["arg"], float)
            eng.qd = np.zeros_like(eng.q)
            eng._state_jumped()  # as the live sync did
        # start / pause / step change the pace, not the trajectory


def replay(path, overrides: dict | None = None, progress: bool = False, rec: RecordingData | None = None,
           desc: str = "replay") -> ReplayResult:
    """``rec``: the recording already read from ``path`` (read it once for several replays)."""
    rec = rec if rec is not None else read_recording(path)
    overrides = dict(overrides or {})
    eng = make_engine(rec, overrides)
    end_tick = rec.report["tick"] if rec.report else None
    bar = _progress(rec, desc) if progress else None
    compared, max_diff, identical = 0, 0.0, True

    def run_to(tick: int):
        while eng.k < tick:
            eng.run_ticks(1)
            if bar is not None:
                bar.update(1)

    for topic, m in rec.events:
        run_to(m["tick"])
        if topic == "/state":
            q_rec = np.asarray(m["q"], float)
            compared += 1
            diff = float(np.max(np.abs(q_rec - eng.q)))
            max_diff = max(max_diff, diff)
            identical = identical and bool(np.array_equal(q_rec, eng.q))
        else:
            apply_event(eng, topic, m, overrides)
    if end_tick is not None:
        run_to(end_tick)
    if bar is not None:
        bar.close()
    return ReplayResult(eng.report(), compared, max_diff, identical and compared > 0, rec.truncated, eng)


def _progress(rec: RecordingData, desc: str = "replay"):
    from tqdm import tqdm

    ticks = [m["tick"] for _, m in rec.events]
    total = rec.report["tick"] if rec.report else (max(ticks) if ticks else 0)
    return tqdm(total=max(0, total - int(rec.meta.get("tick", 0))), unit="tick", unit_scale=True, desc=desc, mininterval=0.5)


# ------------------------------------------------------------------ what-if
@dataclass
class WhatIf:
    """The recording replayed twice: with its own parameters and with ``overrides``."""

    overrides: dict
    original: ReplayResult
    what_if: ReplayResult

    def difference(self) -> dict:
        return report_difference(self.original.report, self.what_if.report)

    def to_json(self) -> dict:
        """``--report FILE``: both reports and their difference (what-if minus original)."""
        return {"overrides": dict(self.overrides), "original": self.original.report, "what_if": self.what_if.report,
                "difference": self.difference()}


def what_if(path, overrides: dict, progress: bool = False, rec: RecordingData | None = None) -> WhatIf:
    rec = rec if rec is not None else read_recording(path)
    original = replay(path, {}, progress, rec=rec, desc="original")
    changed = replay(path, overrides, progress, rec=rec, desc="what-if")
    return WhatIf(dict(overrides), original, changed)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def report_difference(a: dict, b: dict) -> dict:
    """``b - a`` field by field, nested like the reports: numbers give their difference, any
    other value None (equal) or ``{"original": a, "what_if": b}``; a field only one has: None."""
    out = {}
    for k in list(a) + [k for k in b if k not in a]:
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out[k] = report_difference(x, y)
        elif _number(x) and _number(y):
            out[k] = y - x
        else:
            out[k] = None if x == y else {"original": x, "what_if": y}
    return out


def flatten(report: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in report.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _cell(v) -> str:
    if _number(v):
        return f"{v:.6g}"
    return "-" if v is None else str(v)


def format_what_if(w: WhatIf) -> str:
    """The two reports side by side: field, original, what-if, difference (``*``: changed)."""
    a, b = flatten(w.original.report), flatten(w.what_if.report)
    rows = [("field", "original", "what-if", "difference")]
    for k in list(a) + [k for k in b if k not in a]:
        x, y = a.get(k), b.get(k)
        if _number(x) and _number(y):
            d = y - x
            diff = "0" if d == 0 else f"{d:+.4g}"
        else:
            diff = "same" if x == y else "changed"
        rows.append((k, _cell(x), _cell(y), diff))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = []
    for i, r in enumerate(rows):
        mark = " " if i == 0 or r[3] in ("0", "same") else "*"
        lines.append(f"{mark} {r[0]:<{widths[0]}}  {r[1]:>{widths[1]}}  {r[2]:>{widths[2]}}  {r[3]:>{widths[3]}}")
        if i == 0:
            lines.append("  " + "  ".join("-" * w for w in widths))
    return "\n".join(lines)
