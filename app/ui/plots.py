"""Live plots (uPlot, ~10 Hz) over the last 10 s: ||r+||, closest distance vs d_C, sigma_min vs
sigma_thre, tracking error; a shaded band marks when the system was in the boundary layer
(S_Bo or S_Bp) and another when it was fully avoiding (S_p).

:class:`History` keeps one row per snapshot; :class:`PlotsView` turns a time window of it into
the plots' data. The replay viewer feeds the same view from the whole recording.
"""

from __future__ import annotations

import bisect

import numpy as np

from app.control.regions import REGION_INDEX

WINDOW_S = 10.0
COLUMNS = ("t", "r_plus", "dist", "dbar_C", "sigma_min", "sigma_thre", "track_err", "region")
BAND_BL = "rgba(110,120,140,0.20)"  # light grey, as the paper shades the boundary layer (Figs. 6, 9)
BAND_SP = "rgba(224,49,49,0.13)"


def _f(x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v


def snapshot_row(snap, t_s: float | None = None) -> tuple:
    """One row of :data:`COLUMNS` from a :class:`~app.runtime.contracts.Snapshot` (at ``t_s``,
    by default the snapshot's own time)."""
    p = snap.params
    return (
        _f(snap.t_s if t_s is None else t_s), _f(snap.r_plus_norm), _f(snap.min_distance_m), _f(p.get("dbar_C_m")),
        _f(snap.sigma_min), _f(p.get("sigma_thre")), _f(snap.tracking_error_m),
        float(REGION_INDEX.get(snap.region, 0)),
    )


class History:
    """Rows of :data:`COLUMNS`, one per snapshot (deduplicated by time; cleared when time goes back)."""

    def __init__(self, maxlen: int | None = 30 * 12):
        self.maxlen = maxlen
        self.rows: list[tuple] = []
        self.times: list[float] = []

    def clear(self) -> None:
        self.rows.clear()
        self.times.clear()

    def append(self, snap, t_s: float | None = None) -> None:
        row = snapshot_row(snap, t_s)
        t = row[0]
        if not np.isfinite(t):
            return
        if self.times and t < self.times[-1]:  # reset or new scenario
            self.rows.clear()
            self.times.clear()
        if self.times and t == self.times[-1]:
            self.rows[-1] = row
            return
        self.rows.append(row)
        self.times.append(t)
        if self.maxlen is not None and len(self.rows) > self.maxlen:
            drop = len(self.rows) - self.maxlen
            del self.rows[:drop]
            del self.times[:drop]

    def window(self, t_end: float | None = None, span_s: float = WINDOW_S) -> np.ndarray:
        """(n, len(COLUMNS)) rows with t in [t_end - span, t_end]."""
        if not self.rows:
            return np.zeros((0, len(COLUMNS)))
        if t_end is None:
            t_end = self.times[-1]
        i1 = bisect.bisect_right(self.times, t_end)
        i0 = bisect.bisect_left(self.times, t_end - span_s)
        return np.asarray(self.rows[i0:i1], dtype=float).reshape(-1, len(COLUMNS))


def _bands(region: np.ndarray):
    """0/1 indicator series (own scale, fixed [0, 1], filled to 0): full-height shading."""
    bl = ((region == REGION_INDEX["S_Bo"]) | (region == REGION_INDEX["S_Bp"])).astype(float)
    sp = (region == REGION_INDEX["S_p"]).astype(float)
    return bl, sp


def _fill(y: np.ndarray, value: float) -> np.ndarray:
    return np.where(np.isfinite(y), y, value)


def _series(label, stroke, width=1.5, dash=None, fill=None):
    s = {"label": label, "stroke": stroke, "width": width, "points": {"show": False}}
    if dash:
        s["dash"] = dash
    if fill:
        s["fill"] = fill
    return s


def _band_series(label, fill):
    return {"label": label, "stroke": "rgba(0,0,0,0)", "width": 0, "fill": fill, "points": {"show": False}, "scale": "band"}


class PlotsView:
    """Four uPlot charts; :meth:`update` gives them a window of :class:`History` rows."""

    SPECS = (
        # key, title, series (after x), (unused)
        ("r_plus", "‖r₊‖ (risk after φ)", (_series("‖r₊‖", "#1c7ed6", 2.0),), False),
        ("dist", "closest distance to a person [m]", (_series("distance", "#2b8a3e", 2.0),
                                                      _series("d̄_C", "#868e96", 1.5, dash=(6, 4))), False),
        ("sigma", "log₁₀ σ_min of J vs log₁₀ σ_thre", (_series("log₁₀ σ_min (bottom: no active pair)", "#7048e8", 2.0),
                                                       _series("log₁₀ σ_thre", "#868e96", 1.5, dash=(6, 4))), False),
        ("track", "tracking error [m]", (_series("‖x − x_ref‖", "#e8590c", 2.0),), False),
    )

    EMPTY_NOTE = ("<div style='font-size:.85em;color:#868e96;padding:4px 8px'>the plots start with the run's first "
                  "samples (start the run, or play the recording)</div>")

    def __init__(self, gui, aspect: float = 2.1):
        self.handles = {}
        self.note = gui.add_html(self.EMPTY_NOTE)
        self.shown = False  # no plot before two samples: no empty 0-100 axes
        self._r_exp = 0
        empty = np.zeros(2)
        x = np.array([-WINDOW_S, 0.0])
        for key, title, series, log in self.SPECS:
            all_series = ({"label": "t [s]"}, *series, _band_series("boundary layer", BAND_BL), _band_series("avoiding S_p", BAND_SP))
            data = (x,) + tuple(empty for _ in series) + (empty, empty)
            scales = {"x": {"time": False, "range": (-WINDOW_S, 0.0)}, "band": {"auto": False, "range": (0.0, 1.0)}}
            self.handles[key] = gui.add_uplot(data, all_series, title=title, scales=scales, aspect=aspect,
                                              legend={"show": True, "live": False}, cursor={"show": True},
                                              visible=False)

    def _show(self, on: bool) -> None:
        if on == self.shown:
            return
        self.shown = on
        self.note.visible = not on
        for h in self.handles.values():
            h.visible = on

    def update(self, rows: np.ndarray, t_now: float | None = None) -> None:
        """Draw ``rows`` (a window of :class:`History`); fewer than two (a reset, frame 1 of a
        replay) hide the plots and say why, rather than leave the old curves or empty axes."""
        if rows.shape[0] < 2:
            self._show(False)
            return
        self._show(True)
        t_now = rows[-1, 0] if t_now is None else t_now
        x = rows[:, 0] - t_now
        col = {c: rows[:, i] for i, c in enumerate(COLUMNS)}
        bands = _bands(col["region"])
        rp = col["r_plus"]
        # uPlot's tick labels keep 3 decimals: show small risks in units of 10^e
        peak = float(np.nanmax(rp)) if np.isfinite(rp).any() else 0.0
        e = int(np.floor(np.log10(peak))) if peak > 0 else 0
        e = e if e < -1 else 0
        if e != self._r_exp:
            self._r_exp = e
            self.handles["r_plus"].title = "‖r₊‖ (risk after φ)" + (f"  [×10^{e}]" if e else "")
        # The client hands the arrays to uPlot as they are (Float64Array): a NaN would poison its
        # auto-range, so every gap gets a value that reads right.
        self.handles["r_plus"].data = (x, _fill(rp * 10.0 ** (-e), 0.0), *bands)
        dist, dbar = col["dist"], col["dbar_C"]
        top = np.nanmax(np.concatenate([dist, dbar])) * 1.2 if np.isfinite(np.concatenate([dist, dbar])).any() else 1.0
        self.handles["dist"].data = (x, _fill(dist, top), _fill(dbar, top), *bands)  # no person: off the top
        s, th = col["sigma_min"], col["sigma_thre"]
        with np.errstate(divide="ignore", invalid="ignore"):
            ls = np.where(s > 0, np.log10(np.maximum(s, 1e-12)), np.nan)
            lt = np.where(th > 0, np.log10(np.maximum(th, 1e-12)), np.nan)
        ls = np.maximum(ls, -9.0)
        fin = np.concatenate([ls[np.isfinite(ls)], lt[np.isfinite(lt)]])
        floor = float(fin.min()) - 0.5 if fin.size else -6.0
        # no active pair: J has no rows; its singular values vanish as the last risk goes to 0
        # (phi'(0) = 0), so the curve drops to the bottom
        self.handles["sigma"].data = (x, _fill(ls, floor), _fill(lt, floor), *bands)
        self.handles["track"].data = (x, _fill(col["track_err"], 0.0), *bands)
