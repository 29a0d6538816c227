"""``riskspace evaluate``: every human motion x every controller, headless and deterministic.

Each run is a fresh :class:`~app.runtime.engine.Engine` (1 kHz, not real time, no simulated
person) fed by the motion's frames on the tick clock (:class:`~app.runtime.schedule.FrameSchedule`:
frame k at tick round((t_k - t_0)/dt)), run for the motion's duration as fast as the CPU allows.
Nothing depends on wall-clock time or machine load, so the same command writes a byte-identical
``summary.json`` on an idle or a busy machine, serially or with ``--jobs N`` (each motion is one
job; results are gathered and written in a fixed order).

Outputs in ``--out DIR``:

* ``summary.json`` -- ``rows``: one per motion x controller with the motion, the controller,
  the motion's physical avoidability (:mod:`app.sim.avoidability`: verdict, criterion, reason)
  and every field of the engine's report, plus ``clearance_over_dbar_C`` and ``meets_goal``
  with ``goal_failures`` (for avoidable motions: no contact, clearance >= 0.5 d̄_C, joint speed
  and acceleration ratios <= 1; None for unavoidable ones); ``totals`` per controller; ``motions``: each motion's description, duration and avoidability; ``params``: the
  parameter values used. Keys sorted, floats rounded to 6 decimals, no timings, no dates.
* ``summary.md`` -- the same as a readable table.
* ``clearance.png`` -- clearance over time per controller, one panel per motion, the 0.5 d̄_C
  line, unavoidable motions marked.

The controller set is :data:`app.runtime.params.CONTROLLERS` (open-ended: a new controller
registered there is evaluated too): the paper's VIC, its baselines TJ (34) and VL (35), and cbf, a
control-barrier QP safety filter that is not in the paper (app.control.cbf); cbf rows also carry
``cbf_infeasible_ticks`` (ticks its QP fell back to the "get no closer" relaxation). The summary
ends with the controllers side by side (contacts, clearance, tracking error RMS, speed ratio).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.errors import ParamError

SCHEMA = "riskspace-eval/1"
SAMPLE_EVERY_TICKS = 10  # clearance trace at 100 Hz (1 kHz loop)
FLOAT_DECIMALS = 6

# report fields shown in the table (``.get``: some are added by other parts of the engine)
MD_COLUMNS = (
    ("collisions", "contacts", "{:d}"),
    ("min_distance_m", "clearance [m]", "{:.3f}"),
    ("min_self_distance_m", "self [m]", "{:.3f}"),
    ("clearance_over_dbar_C", "clr/d̄_C", "{:.2f}"),
    ("max_joint_speed_ratio", "q̇/q̇max", "{:.2f}"),
    ("max_joint_accel_ratio", "q̈/q̈max", "{:.2f}"),
    ("tracking_error_rms_m", "track RMS [m]", "{:.3f}"),
    ("clearance_below_half_dbar_s", "<½d̄_C [s]", "{:.2f}"),
    ("ssm_violation_s", "SSM viol [s]", "{:.2f}"),
    ("min_ssm_margin_m", "min SSM [m]", "{:.3f}"),
    ("saturated_ticks", "sat ticks", "{:d}"),
    ("streamer_clipped_steps", "clipped", "{:d}"),
    ("cbf_infeasible_ticks", "QP relaxed", "{:d}"),
)
#: the side-by-side tables (one per metric: motions x controllers)
SIDE_BY_SIDE = (
    ("collisions", "contacts", "{:d}"),
    ("min_distance_m", "clearance [m]", "{:.3f}"),
    ("tracking_error_rms_m", "tracking error RMS [m]", "{:.3f}"),
    ("max_joint_speed_ratio", "speed ratio q̇/q̇max", "{:.2f}"),
)


@dataclass(frozen=True)
class RunResult:
    motion: str
    controller: str
    report: dict
    t_s: np.ndarray  # sample times of the trace
    clearance_m: np.ndarray  # min obstacle distance at those ticks (nan: no person / stale)


# ------------------------------------------------------------------------------ one run
def run_motion(motion, controller: str, task: str, overrides: dict | None = None, rate_hz: float = 1000.0,
               T_robot_camera=None):
    """Run one motion with one controller headless; returns a :class:`RunResult`."""
    from app.runtime.engine import Engine, EngineConfig
    from app.runtime.schedule import FrameSchedule

    params = dict(overrides or {})
    params.update(controller=controller, task=task)
    cam = None if T_robot_camera is None else tuple(map(tuple, np.asarray(T_robot_camera, float).tolist()))
    eng = Engine(EngineConfig(rate_hz=rate_hz, realtime=False, scenario=None, source=f"motion:{motion.name}",
                              autostart=True, T_robot_camera=cam), params)
    eng.set_schedule(FrameSchedule.from_frames(motion.frames, eng.dt_s, 0, f"motion:{motion.name}", eng.rejects))
    n = int(round(motion.duration_s * rate_hz)) + 1
    ts, cs = [], []
    done = 0
    while done < n:
        step = min(SAMPLE_EVERY_TICKS, n - done)
        eng.run_ticks(step)
        done += step
        s = eng.last_tick_summary()
        ts.append(eng.k * eng.dt_s)
        d = float("nan") if s is None or not math.isfinite(s[0]) else float(s[0])
        cs.append(d)
    report = dict(eng.report())  # cbf runs: with cbf_infeasible_ticks (app.runtime.engine.Engine.report)
    if getattr(motion, "rejected_lines", 0):
        report["rejected_frames"] = int(report.get("rejected_frames", 0)) + int(motion.rejected_lines)
    return RunResult(motion.name, controller, report, np.array(ts), np.array(cs))


def _motion_job(args):
    """One process job: the avoidability of a motion and its runs with every controller."""
    motion, controllers, task, overrides, rate_hz, cam = args
    from app.runtime import params as P
    from app.sim.avoidability import analyse_motion

    p = P.apply_changes(P.defaults(), {**overrides, "task": task})
    av = analyse_motion(motion, dbar_C_m=p["dbar_C_m"], dbar_J_deg=p["dbar_J_deg"], task=task, T_robot_camera=cam)
    runs = [run_motion(motion, c, task, overrides, rate_hz, cam) for c in controllers]
    return motion.name, av, runs


# ------------------------------------------------------------------------------ the battery
def evaluate(motions, controllers=None, task: str = "triangle", overrides: dict | None = None, jobs: int = 1,
             rate_hz: float = 1000.0, progress: bool = True, T_robot_camera=None) -> dict:
    """Run the battery; returns ``{"summary": dict (what summary.json holds), "traces": {...},
    "avoidability": {...}}``."""
    from app.runtime import params as P

    controllers = list(controllers or P.CONTROLLERS)
    for c in controllers:
        if c not in P.CONTROLLERS:
            raise ParamError("controllers", f"unknown controller {c!r}; choose from {', '.join(P.CONTROLLERS)}")
    if task not in P.TASKS:
        raise ParamError("task", f"must be one of {', '.join(P.TASKS)}, got {task!r}")
    overrides = {k: v for k, v in (overrides or {}).items() if k not in ("controller", "task")}
    params = P.apply_changes(P.defaults(), {**overrides, "task": task})
    motions = list(motions)
    names = [m.name for m in motions]
    if len(set(names)) != len(names):
        raise ParamError("motions", "motion names must be unique")
    jobs = max(1, int(jobs))
    cam = None if T_robot_camera is None else np.asarray(T_robot_camera, float)
    work = [(m, controllers, task, overrides, rate_hz, cam) for m in motions]
    results = {}
    from tqdm import tqdm

    with tqdm(total=len(motions) * len(controllers), unit="run", desc="evaluate", disable=not progress,
              mininterval=0.5) as bar:
        if jobs == 1 or len(motions) == 1:
            for w in work:
                name, av, runs = _motion_job(w)
                results[name] = (av, runs)
                bar.update(len(runs))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=min(jobs, len(motions)), mp_context=mp.get_context("spawn")) as ex:
                futs = [ex.submit(_motion_job, w) for w in work]
                for f in as_completed(futs):
                    name, av, runs = f.result()
                    results[name] = (av, runs)
                    bar.update(len(runs))
    dbar = float(params["dbar_C_m"])
    rows, motion_rows, traces = [], [], {}
    for m in motions:  # the caller's order, whatever order the jobs finished in
        av, runs = results[m.name]
        motion_rows.append({"name": m.name, "description": m.description, "duration_s": m.duration_s,
                            "frames": len(m.frames), **{f"avoidability_{k}": v for k, v in av.to_json().items()}})
        for r in runs:
            rep = r.report
            clr = rep.get("min_distance_m")
            row = {"motion": m.name, "controller": r.controller, "avoidable": av.avoidable,
                   "avoidability_criterion": av.criterion, "avoidability_reason": av.reason,
                   "best_possible_clearance_m": av.best_clearance_m, **rep}
            row["clearance_over_dbar_C"] = None if clr is None else clr / dbar
            fails = _goal_failures(row, dbar) if av.avoidable else None
            row["goal_failures"] = fails
            row["meets_goal"] = None if fails is None else not fails
            rows.append(row)
            traces[(m.name, r.controller)] = (r.t_s, r.clearance_m)
    summary = {
        "schema": SCHEMA,
        "task": task,
        "controllers": controllers,
        "rate_hz": rate_hz,
        "dbar_C_m": dbar,
        "margin_m": 0.5 * dbar,
        "params": {k: v for k, v in params.items() if k != "controller"},
        "motions": motion_rows,
        "rows": rows,
        "totals": _totals(rows, controllers),
    }
    return {"summary": _clean(summary), "traces": traces,
            "avoidability": {m.name: results[m.name][0] for m in motions}}


def _goal_failures(row: dict, dbar: float) -> list[str]:
    """Issue 8's bar for an avoidable motion, as the list of what fails: contacts, clearance
    below 0.5 d̄_C, joint speed or acceleration ratio above 1 (where the report has them)."""
    out = []
    if row.get("collisions", 0):
        d_self = row.get("min_self_distance_m")
        self_hit = d_self is not None and d_self <= 0.0
        out.append(f"{row['collisions']} contact(s)" + (f" (self-collision: min self distance {d_self:.3f} m)" if self_hit else ""))
    clr = row.get("min_distance_m")
    if clr is not None and clr < 0.5 * dbar - 1e-9:
        out.append(f"clearance {clr:.3f} m < {0.5 * dbar:.3f} m")
    for k, label in (("max_joint_speed_ratio", "speed ratio"), ("max_joint_accel_ratio", "accel ratio")):
        v = row.get(k)
        if v is not None and v > 1.0 + 1e-9:
            out.append(f"{label} {v:.3f} > 1")
    return out


def _totals(rows, controllers) -> dict:
    out = {}
    for c in controllers:
        mine = [r for r in rows if r["controller"] == c]
        av = [r for r in mine if r["avoidable"]]
        out[c] = {"runs": len(mine), "contacts": int(sum(r.get("collisions", 0) for r in mine)),
                  "avoidable_runs": len(av), "avoidable_meeting_goal": int(sum(1 for r in av if r["meets_goal"])),
                  "avoidable_with_contact": int(sum(1 for r in av if r.get("collisions", 0) > 0))}
    # VIC's clearance against the best baseline, motion by motion
    if "vic" in controllers and len(controllers) > 1:
        by = {}
        for r in rows:
            by.setdefault(r["motion"], {})[r["controller"]] = r.get("min_distance_m")
        wins = 0
        for m, d in by.items():
            others = [v for c, v in d.items() if c != "vic" and v is not None]
            if d.get("vic") is not None and (not others or d["vic"] >= max(others) - 1e-9):
                wins += 1
        out["vic_clearance_at_least_best_other"] = {"motions": wins, "of": len(by)}
    return out


def _clean(x):
    """JSON-safe, deterministic: floats rounded, non-finite -> None, tuples -> lists."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        if not math.isfinite(v):
            return None
        v = round(v, FLOAT_DECIMALS)
        return 0.0 if v == 0 else v
    return x


# ------------------------------------------------------------------------------ writing
def write_outputs(result: dict, out_dir) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = result["summary"]
    paths = {"json": out / "summary.json", "md": out / "summary.md", "png": out / "clearance.png"}
    paths["json"].write_text(json.dumps(s, indent=1, sort_keys=True, allow_nan=False) + "\n")
    paths["md"].write_text(format_markdown(s))
    plot_clearance(result, paths["png"])
    return paths


def _fmt(v, spec):
    if v is None:
        return "–"
    try:
        return spec.format(v)
    except (ValueError, TypeError):
        return str(v)


def format_markdown(s: dict) -> str:
    dbar = s["dbar_C_m"]
    lines = [f"# Safety evaluation: {len(s['motions'])} motions × {', '.join(s['controllers'])} (task {s['task']})",
             "",
             f"d̄_C = {dbar:g} m, goal margin 0.5·d̄_C = {s['margin_m']:g} m, loop {s['rate_hz']:g} Hz, headless "
             "(frames on the tick clock). Clearance = closest approach of any robot capsule to any person capsule "
             "over the run (negative: penetration); *self*: closest approach between the arm's own links (contacts count both). `avoidable`: physically avoidable from geometry and joint limits "
             "alone (app/sim/avoidability.py); *best*: the clearance its coarse search finds achievable (an estimate, "
             "not a bound); ✔/✘ in *goal*: contacts 0, clearance ≥ 0.5·d̄_C, speed and acceleration ratios ≤ 1.", ""]
    head = ["motion", "avoidable", "best [m]", "ctrl"] + [c[1] for c in MD_COLUMNS] + ["goal"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join("---" for _ in head) + "|")
    for r in s["rows"]:
        goal = "" if r.get("meets_goal") is None else ("✔" if r["meets_goal"] else "✘")
        best = r.get("best_possible_clearance_m")
        cells = [r["motion"], "yes" if r["avoidable"] else "**no**",
                 "≥0.5" if best is not None and best >= 0.5 else _fmt(best, "{:.3f}"), r["controller"]]
        cells += [_fmt(r.get(k), spec) for k, _, spec in MD_COLUMNS] + [goal]
        lines.append("| " + " | ".join(cells) + " |")
    lines += format_side_by_side(s)
    lines += ["", "## Totals", ""]
    for c, t in s["totals"].items():
        if c == "vic_clearance_at_least_best_other":
            lines.append(f"- VIC's clearance ≥ the best other controller's on {t['motions']} of {t['of']} motions")
        else:
            lines.append(f"- **{c}**: {t['contacts']} contacts in {t['runs']} runs; on avoidable motions "
                         f"{t['avoidable_meeting_goal']}/{t['avoidable_runs']} meet the goal, "
                         f"{t['avoidable_with_contact']} with contact")
    missed = [r for r in s["rows"] if r.get("goal_failures")]
    lines += ["", "## Avoidable motions where the goal is missed", ""]
    lines += [f"- {r['motion']} / {r['controller']}: {'; '.join(r['goal_failures'])}" for r in missed] or ["- none"]
    lines += ["", "## Motions and their avoidability", ""]
    for m in s["motions"]:
        verdict = "avoidable" if m["avoidability_avoidable"] else f"**unavoidable** ({m['avoidability_criterion']})"
        lines.append(f"- **{m['name']}** ({m['duration_s']:.1f} s, {m['frames']} frames): {m['description']}. "
                     f"*{verdict}*: {m['avoidability_reason']}; best possible clearance (coarse DP estimate) "
                     f"{_fmt(m['avoidability_best_clearance_m'], '{:.3f}')} m.")
    return "\n".join(lines) + "\n"


def format_side_by_side(s: dict) -> list[str]:
    """The controllers side by side: one table per metric of :data:`SIDE_BY_SIDE`, a row per
    motion, a column per controller (cbf is not in the paper; see app.control.cbf)."""
    ctrls = s["controllers"]
    by = {(r["motion"], r["controller"]): r for r in s["rows"]}
    lines = ["", "## Controllers side by side", ""]
    for key, label, spec in SIDE_BY_SIDE:
        lines += [f"**{label}**", "", "| motion | " + " | ".join(ctrls) + " |", "|" + "|".join("---" for _ in range(len(ctrls) + 1)) + "|"]
        for m in s["motions"]:
            cells = [_fmt(by.get((m["name"], c), {}).get(key), spec) for c in ctrls]
            lines.append(f"| {m['name']} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def plot_clearance(result: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result["summary"]
    motions = [m["name"] for m in s["motions"]]
    ctrls = s["controllers"]
    av = result["avoidability"]
    ncol = min(4, max(1, len(motions)))
    nrow = int(math.ceil(len(motions) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 2.8 * nrow), squeeze=False, sharey=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    margin = s["margin_m"]
    for i, name in enumerate(motions):
        ax = axes[i // ncol][i % ncol]
        for j, c in enumerate(ctrls):
            t, d = result["traces"][(name, c)]
            ax.plot(t, np.clip(d, -0.2, 0.6), lw=1.0, color=colors[j % len(colors)], label=c)  # clipped at 0.6 m
        ax.axhline(margin, color="k", ls="--", lw=0.8)
        ax.axhline(0.0, color="r", lw=0.6)
        a = av[name]
        if a.onset_s is not None:
            ax.axvline(a.onset_s, color="0.5", ls=":", lw=0.8)  # the person enters the buffer of the nominal arm
        title = name
        if not a.avoidable:
            title += "  [UNAVOIDABLE]"
            ax.set_facecolor("#fdecec")
            if a.t_s is not None:
                ax.axvline(a.t_s, color="r", ls=":", lw=1.0)
        ax.set_title(title, fontsize=9, color="k" if a.avoidable else "#b00000")
        ax.set_ylim(-0.2, 0.65)
        dur = next((m["duration_s"] for m in s["motions"] if m["name"] == name), None)
        if dur:
            ax.set_xlim(0.0, dur)
        ax.grid(alpha=0.3)
        if i % ncol == 0:
            ax.set_ylabel("clearance [m]")
        if i + ncol >= len(motions):
            ax.set_xlabel("t [s]")
    for k in range(len(motions), nrow * ncol):
        axes[k // ncol][k % ncol].axis("off")
    axes[0][0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"clearance per controller (task {s['task']}; clipped at 0.6 m); dashed: 0.5·d̄_C = {margin:g} m; "
                 "grey dotted: the person enters the buffer; red: unavoidable from there", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)


# ------------------------------------------------------------------------------ CLI helper
def parse_controllers(text: str | None) -> list[str]:
    from app.runtime import params as P

    if not text:
        return list(P.CONTROLLERS)
    out = [c.strip() for c in text.split(",") if c.strip()]
    for c in out:
        if c not in P.CONTROLLERS:
            raise ParamError("controllers", f"unknown controller {c!r}; choose from {', '.join(P.CONTROLLERS)}")
    return out


def select_motions(motions_dir=None, only: str | None = None, cut_s: float | None = None):
    from app.sim.motions import builtin_motions, load_motions

    motions = load_motions(motions_dir) if motions_dir else builtin_motions()
    if only:
        want = [w.strip() for w in only.split(",") if w.strip()]
        known = {m.name: m for m in motions}
        missing = [w for w in want if w not in known]
        if missing:
            raise ParamError("only", f"unknown motion(s) {', '.join(missing)}; choose from {', '.join(known)}")
        motions = [known[w] for w in want]
    if cut_s:
        motions = [m.cut(cut_s) for m in motions]
    return motions


__all__ = ["evaluate", "run_motion", "write_outputs", "format_markdown", "plot_clearance", "parse_controllers",
           "select_motions", "RunResult", "SCHEMA"]
