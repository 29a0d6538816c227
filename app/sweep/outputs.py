"""What a sweep writes: DIR/sweep.csv (one row per recording x grid point: the grid values, the
report's fields, ``error``), DIR/sweep.parquet when pyarrow is installed, and the figures:

* ``clearance_vs_tracking.png``: each row's clearance (``min_distance_m``, closest approach to a
  person) against its tracking error (``tracking_error_rms_m``); the Pareto front — rows no other
  row beats on both (more clearance *and* less error) — joined and ringed;
* ``heatmap_<A>_<B>.png`` for each pair of grid axes: the worst clearance (min over the recordings
  and the other axes) and the mean tracking error at each (A, B).

Floats are written with ``repr`` (shortest round-trip), so the CSV reads back bit for bit.
"""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

CLEARANCE = "min_distance_m"
TRACKING = "tracking_error_rms_m"


def columns(rows: list[dict]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    return [c for c in cols if c != "error"] + ["error"]


def write_csv(rows: list[dict], path: Path) -> Path:
    cols = columns(rows)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, restval="")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return path


def write_parquet(rows: list[dict], path: Path) -> Path | None:
    """None when pyarrow is not installed (it is optional)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    cols = columns(rows)
    pq.write_table(pa.table({c: [r.get(c) for r in rows] for c in cols}), path)
    return path


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the (error, clearance) points that no other point dominates (error no larger and
    clearance no smaller, one of them strictly), by increasing error."""
    front = []
    for i, (e, c) in enumerate(points):
        if not any((e2 <= e and c2 >= c) and (e2 < e or c2 > c) for k, (e2, c2) in enumerate(points) if k != i):
            front.append(i)
    return sorted(front, key=lambda i: (points[i][0], -points[i][1]))


def _finite(r: dict, *keys) -> bool:
    return all(isinstance(r.get(k), (int, float)) and math.isfinite(r[k]) for k in keys)


def plot_tradeoff(rows: list[dict], axes: list[str], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if not r["error"] and _finite(r, CLEARANCE, TRACKING)]
    pts = [(r[TRACKING], r[CLEARANCE]) for r in ok]
    front = pareto_front(pts)
    fig, ax = plt.subplots(figsize=(7, 5))
    labels = sorted({_label(r, axes) for r in ok})
    cmap = plt.get_cmap("tab20", max(1, len(labels)))
    for k, lab in enumerate(labels):
        mine = [p for r, p in zip(ok, pts) if _label(r, axes) == lab]
        ax.scatter([p[0] for p in mine], [p[1] for p in mine], s=22, color=cmap(k), label=lab)
    if front:
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1, label="Pareto front")
        ax.scatter([pts[i][0] for i in front], [pts[i][1] for i in front], s=90, facecolors="none", edgecolors="k")
    ax.set_xlabel("tracking error RMS [m]  (less is better)")
    ax.set_ylabel("clearance: closest approach to a person [m]  (more is better)")
    ax.set_title(f"{len(ok)} replays: clearance vs tracking error")
    ax.grid(alpha=0.3)
    if labels:
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_heatmaps(rows: list[dict], axes: list[str], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib import patheffects

    paths = []
    for a, b in itertools.combinations(axes, 2):
        va = _values(rows, a)
        vb = _values(rows, b)
        clear = np.full((len(vb), len(va)), np.nan)
        track = np.full((len(vb), len(va)), np.nan)
        for x, y in itertools.product(range(len(va)), range(len(vb))):
            cell = [r for r in rows if not r["error"] and r[a] == va[x] and r[b] == vb[y]]
            cs = [r[CLEARANCE] for r in cell if _finite(r, CLEARANCE)]
            ts = [r[TRACKING] for r in cell if _finite(r, TRACKING)]
            clear[y, x] = min(cs) if cs else np.nan
            track[y, x] = float(np.mean(ts)) if ts else np.nan
        fig, axs = plt.subplots(1, 2, figsize=(10, 4.2))
        for axp, data, title, cm in ((axs[0], clear, "worst clearance [m]", "viridis"), (axs[1], track, "mean tracking error RMS [m]", "magma_r")):
            im = axp.imshow(data, origin="lower", cmap=cm, aspect="auto")
            axp.set_xticks(range(len(va)), [str(v) for v in va])
            axp.set_yticks(range(len(vb)), [str(v) for v in vb])
            axp.set_xlabel(a)
            axp.set_ylabel(b)
            axp.set_title(title)
            for x, y in itertools.product(range(len(va)), range(len(vb))):
                if np.isfinite(data[y, x]):
                    axp.text(x, y, f"{data[y, x]:.3g}", ha="center", va="center", fontsize=8, color="k",
                             path_effects=[patheffects.withStroke(linewidth=2.5, foreground="w")])
            fig.colorbar(im, ax=axp)
        fig.tight_layout()
        p = out / f"heatmap_{a}_{b}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def _values(rows, axis):
    seen = []
    for r in rows:
        if r[axis] not in seen:
            seen.append(r[axis])
    return seen


def _label(r: dict, axes: list[str]) -> str:
    return ", ".join(f"{a}={r[a]}" for a in axes) or "as recorded"


def write_outputs(result, out_dir) -> dict:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": write_csv(result.rows, out / "sweep.csv")}
    parquet = write_parquet(result.rows, out / "sweep.parquet")
    if parquet is not None:
        paths["parquet"] = parquet
    paths["tradeoff"] = plot_tradeoff(result.rows, result.axes, out / "clearance_vs_tracking.png")
    paths["heatmaps"] = plot_heatmaps(result.rows, result.axes, out)
    return paths
