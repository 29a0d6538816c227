"""Clearance against tracking error, per controller and task setting: ``python -m app.sim.tradeoff``.

Every controller in :data:`app.runtime.params.CONTROLLERS` (vic, tj, vl, and any registered
later, e.g. a control-barrier filter) runs the built-in human motions (app.sim.motions) headless
with each task setting of :data:`SETTINGS`, through the same :func:`app.evaluate.run_motion` as
``riskspace evaluate``. Per (controller, setting) it reports, over the avoidable motions that come
within the buffer (``stand_far`` is the nobody-near control case, reported on its own):

* ``tracking_rms_m`` -- the pooled RMS tracking error ``sqrt(mean_motions(rms_i^2))``;
* ``clearance_min_m`` / ``clearance_mean_m`` -- the worst and the mean closest approach;
* ``contacts`` -- robot-person or self contacts;
* ``free_rms_m`` -- the RMS tracking error on ``stand_far`` (nobody within d̄_C).

Outputs ``DIR/tradeoff.json`` (every run's numbers, keys sorted, floats rounded), ``DIR/tradeoff.md``
(the aggregate as a table) and
``DIR/tradeoff.png`` (clearance against tracking error; one marker per controller, one point per
setting, lines join a controller's settings). Deterministic: headless runs on the tick clock.

The settings: ``paper`` is the task as the paper runs it (K_x = 10, B_x = 6.3246, the bare
triangle whose first vertex is 11.5 cm from the tool, orientation rows at full weight, no
posture); the others are the Cartesian task as ``serve`` and ``evaluate`` run it by default
(lead-in, position first ``W_ori = 0``, posture ``K_null = 6.25``) at three stiffnesses, and
with a 15 and a 10 cm buffer (how much tracking a thinner buffer buys, at what clearance).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

SERVE_TASK = {"task_lead_in_s": 1.5, "W_ori": 0.0, "K_null": 6.25}

#: name -> parameter overrides (the rest are the defaults of app.runtime.params)
SETTINGS: dict[str, dict] = {
    "paper K10": {"K_x": 10.0, "B_x": 6.3246, "task_lead_in_s": 0.0, "W_ori": 1.0, "K_null": 0.0},
    "K10": {"K_x": 10.0, "B_x": 6.3246, **SERVE_TASK},
    "K50": {"K_x": 50.0, "B_x": 14.1421, **SERVE_TASK},
    "K100": {"K_x": 100.0, "B_x": 20.0, **SERVE_TASK},
    "K50 d̄_C 0.15": {"K_x": 50.0, "B_x": 14.1421, **SERVE_TASK, "dbar_C_m": 0.15},
    "K50 d̄_C 0.10": {"K_x": 50.0, "B_x": 14.1421, **SERVE_TASK, "dbar_C_m": 0.10},
}
DEFAULT_SETTING = "K50"  # the defaults of serve, record and evaluate
FREE_MOTION = "stand_far"  # the control case: nobody within d̄_C
DECIMALS = 6


def _in_order(per: dict):
    """A controller's settings in :data:`SETTINGS` order (JSON files hold them sorted by name)."""
    order = list(SETTINGS)
    return sorted(per.items(), key=lambda kv: (order.index(kv[0]) if kv[0] in order else len(order), kv[0]))


def run_grid(motions, controllers, settings: dict, progress: bool = True) -> list[dict]:
    """One row per (setting, controller, motion) with the report fields the trade-off uses."""
    from app.evaluate import run_motion

    rows = []
    total = len(settings) * len(controllers) * len(motions)
    done = 0
    for sname, over in settings.items():
        for c in controllers:
            for m in motions:
                rep = run_motion(m, c, "triangle", over).report
                rows.append({"setting": sname, "controller": c, "motion": m.name,
                             "tracking_rms_m": rep["tracking_error_rms_m"], "clearance_m": rep["min_distance_m"],
                             "contacts": rep["collisions"], "max_accel_ratio": rep["max_joint_accel_ratio"],
                             "max_speed_ratio": rep["max_joint_speed_ratio"]})
                done += 1
                if progress:
                    print(f"[{done}/{total}] {sname:14s} {c:4s} {m.name:18s} track {rep['tracking_error_rms_m']:.4f} m "
                          f"clearance {rep['min_distance_m']:.3f} m", file=sys.stderr, flush=True)
    return rows


def aggregate(rows: list[dict], avoidable: dict[str, bool]) -> dict:
    """Per (controller, setting): pooled tracking RMS and clearance over the avoidable motions a
    person enters (all but :data:`FREE_MOTION`), and the nobody-near RMS."""
    out: dict = {}
    for r in rows:
        key = (r["controller"], r["setting"])
        out.setdefault(key, []).append(r)
    agg = {}
    for (c, s), rr in out.items():
        busy = [r for r in rr if r["motion"] != FREE_MOTION and avoidable.get(r["motion"], True)]
        free = [r for r in rr if r["motion"] == FREE_MOTION]
        clr = [r["clearance_m"] for r in busy if r["clearance_m"] is not None]
        agg.setdefault(c, {})[s] = {
            "motions": [r["motion"] for r in busy],
            "tracking_rms_m": math.sqrt(sum(r["tracking_rms_m"] ** 2 for r in busy) / len(busy)) if busy else None,
            "clearance_min_m": min(clr) if clr else None,
            "clearance_mean_m": sum(clr) / len(clr) if clr else None,
            "contacts": int(sum(r["contacts"] for r in busy)),
            "free_rms_m": free[0]["tracking_rms_m"] if free else None,
        }
    return agg


def _round(x):
    if isinstance(x, dict):
        return {str(k): _round(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_round(v) for v in x]
    if isinstance(x, float):
        return round(x, DECIMALS) if math.isfinite(x) else None
    return x


def plot(agg: dict, path: Path, reference: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    markers = {"vic": "o", "tj": "s", "vl": "^", "cbf": "D"}
    colors = {"vic": "C0", "tj": "C1", "vl": "C2", "cbf": "C3"}
    for i, (c, per) in enumerate(sorted(agg.items(), key=lambda kv: (kv[0] != "vic", kv[0]))):
        pts = [(s, v) for s, v in _in_order(per) if v["tracking_rms_m"] is not None and v["clearance_mean_m"] is not None]
        xs = [v["tracking_rms_m"] for _, v in pts]
        ys = [v["clearance_mean_m"] for _, v in pts]
        line, = ax.plot(xs, ys, marker=markers.get(c, "x"), lw=0.8, color=colors.get(c, f"C{4 + i}"),
                        label=f"{c} (mean clearance)")
        ax.scatter(xs, [v["clearance_min_m"] for _, v in pts], marker=markers.get(c, "x"), facecolors="none",
                   edgecolors=line.get_color(), s=30, label=f"{c} (worst clearance)")
        for (s, v), x, y in zip(pts, xs, ys):
            n = v["contacts"]
            ax.annotate(s.replace("d̄_C", r"$\bar d_C$") + (f", {n} contact{'s' if n > 1 else ''}" if n else ""), (x, y), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
    if reference:  # the bar of issue 13: VIC's RMS at most 2x the cbf filter's (measured here)
        ax.axvline(2 * reference["tracking_rms_m"], color="0.5", ls=":", lw=0.9,
                   label=f"2 x cbf's pooled RMS ({reference['setting']})")
    ax.axhline(0.125, color="k", ls="--", lw=0.7)
    ax.set_xscale("log")
    from matplotlib.ticker import NullFormatter

    ax.xaxis.set_minor_formatter(NullFormatter())  # decade labels only: the minor ones overlapped
    worst = [v["clearance_min_m"] for per in agg.values() for v in per.values() if v["clearance_min_m"] is not None]
    ax.set_ylim(bottom=min([0.0] + worst) - 0.01)
    ax.axhline(0.0, color="r", lw=0.6)  # below: contact
    ax.set_xlabel("tracking error, pooled RMS over the motions [m] (log)")
    ax.set_ylabel("closest approach to a person [m]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("clearance against tracking (avoidable motions a person enters; dashed: $0.5\\,\\bar d_C$ of the default)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=150, metadata={"Software": None})
    plt.close(fig)


def cbf_reference(agg: dict) -> dict | None:
    """The cbf filter's pooled tracking RMS as measured in this run (its default setting, else its
    first), or None when cbf did not run."""
    per = agg.get("cbf")
    if not per:
        return None
    name = DEFAULT_SETTING if DEFAULT_SETTING in per else next(iter(per))
    return {"setting": name, "tracking_rms_m": per[name]["tracking_rms_m"]}


def format_markdown(doc: dict) -> str:
    """The aggregate as a table (what tradeoff.md holds)."""
    lines = ["# Clearance against tracking error (`python -m app.sim.tradeoff`)", "",
             "Per controller and task setting, over the avoidable motions a person enters ("
             + ", ".join(sorted({r["motion"] for r in doc["rows"] if r["motion"] != doc["free_motion"]})) + "): "
             "pooled RMS tracking error, worst and mean closest approach, contacts; *nobody near*: the RMS "
             f"on `{doc['free_motion']}`. Settings:", ""]
    for name, over in _in_order(doc["settings"]):
        lines.append(f"- **{name}**: " + ", ".join(f"{k} = {v:g}" for k, v in sorted(over.items())))
    lines += ["", "| controller | setting | track RMS [m] | worst clearance [m] | mean clearance [m] | contacts | nobody near RMS [m] |",
              "|---|---|---|---|---|---|---|"]
    for c, per in sorted(doc["aggregate"].items(), key=lambda kv: (kv[0] != "vic", kv[0])):
        for sname, v in _in_order(per):
            f = (lambda x, d=3: "–" if x is None else f"{x:.{d}f}")
            lines.append(f"| {c} | {sname} | {f(v['tracking_rms_m'])} | {f(v['clearance_min_m'])} | "
                         f"{f(v['clearance_mean_m'])} | {v['contacts']} | {f(v['free_rms_m'], 4)} |")
    lines += ["", "VL has no d̄_C (its activation is the d_m of (36)), so its rows with another d̄_C repeat its rows "
              "without. cbf ignores the task gains and d̄_C (its margin is `cbf_margin_m`), so it runs at the default "
              "setting only; the dotted line in tradeoff.png is 2 x its measured pooled RMS. Contacts count self contacts too."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m app.sim.tradeoff", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output directory (tradeoff.json, tradeoff.png)")
    ap.add_argument("--only", help="comma-separated motion names (default: all built-in motions)")
    ap.add_argument("--controllers", help="comma-separated (default: every registered controller)")
    ap.add_argument("--settings", help=f"comma-separated subset of: {', '.join(SETTINGS)}")
    ap.add_argument("--cut", type=float, default=None, help="cut every motion to this many seconds")
    ap.add_argument("--merge", nargs="*", help="tradeoff.json files of earlier runs to join into this one")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    from app.errors import RiskspaceError
    from app.evaluate import parse_controllers, select_motions
    from app.sim.avoidability import analyse_motion

    try:
        motions = select_motions(None, a.only, a.cut)
        controllers = parse_controllers(a.controllers)
        names = [s.strip() for s in a.settings.split(",")] if a.settings else list(SETTINGS)
        bad = [s for s in names if s not in SETTINGS]
        if bad:
            print(f"tradeoff: unknown setting(s) {', '.join(bad)}; choose from {', '.join(SETTINGS)}", file=sys.stderr)
            return 2
    except RiskspaceError as exc:
        print(f"tradeoff: {exc}", file=sys.stderr)
        return 2
    settings = {s: SETTINGS[s] for s in names}
    avoidable = {m.name: analyse_motion(m).avoidable for m in motions}
    rows, run_ctrls = [], list(controllers)
    for path in a.merge or ():  # earlier runs (other settings or controllers) joined into this output
        old = json.loads(Path(path).read_text())
        rows += old["rows"]
        settings.update({k: v for k, v in old["settings"].items() if k not in settings})
        avoidable.update(old["avoidable"])
        controllers += [c for c in old["controllers"] if c not in controllers]
    # unavoidable motions say nothing about the trade-off (the aggregate leaves them out): not run
    run_on = [m for m in motions if avoidable[m.name]]
    rerun = {(c, s) for c in run_ctrls for s in names}  # a merged file's rows of what runs again are replaced
    rows = [r for r in rows if (r["controller"], r["setting"]) not in rerun]
    rows += run_grid(run_on, run_ctrls, {k: v for k, v in settings.items() if k in names}, progress=not a.quiet)
    agg = aggregate(rows, avoidable)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {"schema": "riskspace-tradeoff/1", "settings": settings, "controllers": controllers,
           "avoidable": avoidable, "free_motion": FREE_MOTION, "rows": rows, "aggregate": agg,
           "cbf_reference": cbf_reference(agg)}
    (out / "tradeoff.json").write_text(json.dumps(_round(doc), indent=1, sort_keys=True, allow_nan=False) + "\n")
    plot(agg, out / "tradeoff.png", cbf_reference(agg))
    (out / "tradeoff.md").write_text(format_markdown(_round(doc)))
    for c, per in agg.items():
        for s, v in per.items():
            print(f"{c:4s} {s:14s} track {v['tracking_rms_m']:.4f} m  clearance min {v['clearance_min_m']:.3f} "
                  f"mean {v['clearance_mean_m']:.3f} m  contacts {v['contacts']}  nobody-near "
                  f"{(v['free_rms_m'] or float('nan')):.4f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
