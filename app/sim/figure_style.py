"""Journal-figure vocabulary for the paper's simulations: style, controller colours, region
legend, log-axis floors, the claims box and saving (PNG at ``PNG_DPI`` + PDF).

Drawing uses ``matplotlib.figure.Figure`` directly (no pyplot, no global figure state), so a
figure can be built, inspected by a test and saved without a display. The figures themselves
are in ``app.sim.figures``.

Region names and their meaning are eq (25) of the paper (``app.control.regions``):
S_o no active risk, S_p every sigma_i >= sigma_thre (Psi = I), S_Bp some and S_Bo every
sigma_i < sigma_thre (the boundary layer S_B = S_Bo u S_Bp, eq 26).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.control.regions import REGION_INDEX, REGIONS, S_BO, S_BP, S_O, S_P

PNG_DPI = 200  # >= 150 for print; the PDF is vector
WIDTH_IN = 6.85  # a double-column journal figure (174 mm)

STYLE = {
    "font.family": "serif",
    "font.serif": ["STIXGeneral", "DejaVu Serif"],
    "mathtext.fontset": "stix",
    "font.size": 8.5,
    "axes.titlesize": 9,
    "axes.labelsize": 8.5,
    "legend.fontsize": 7.5,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.linewidth": 0.6,
    "lines.linewidth": 1.2,
    "legend.frameon": True,
    "legend.framealpha": 0.9,
    "legend.edgecolor": "0.8",
    "pdf.fonttype": 42,  # TrueType in the PDF (journals reject Type 3 fonts)
    "savefig.dpi": PNG_DPI,
}


# ------------------------------------------------------------------------------ controllers
@dataclass(frozen=True)
class CurveStyle:
    color: str
    linestyle: str | tuple
    label: str


# Okabe-Ito colours (colour-blind safe) and distinct dashes (readable in grey print).
_PAPER_CONTROLLERS = {
    "VIC": CurveStyle("#0072B2", "-", "VIC (proposed, (14))"),
    "TJ": CurveStyle("#E69F00", "--", "TJ, transpose Jacobian (34)"),
    "VL": CurveStyle("#009E73", "-.", "VL, velocity level (35)"),
}
_EXTRA_COLORS = ("#CC79A7", "#882255", "#44AA99", "#999933")
_EXTRA_DASHES = ((0, (1, 1.2)), (0, (3, 1, 1, 1, 1, 1)), (0, (5, 2)), (0, (1, 2)))
_extra_controllers: dict[str, CurveStyle] = {}


def register_controller(name: str, label: str | None = None, color: str | None = None, linestyle=None) -> CurveStyle:
    """Give a controller that is not one of the paper's its own style, used in every figure.

    Its label always says "not in the paper". Unregistered names are registered on first use,
    in that order, so a name keeps its colour across figures of one process."""
    if name in _PAPER_CONTROLLERS:
        raise ValueError(f"{name} is one of the paper's controllers")
    k = len(_extra_controllers) % len(_EXTRA_COLORS)
    text = label or name
    if "not in the paper" not in text:
        text = f"{text} (not in the paper)"
    style = CurveStyle(color or _EXTRA_COLORS[k], linestyle or _EXTRA_DASHES[k], text)
    _extra_controllers[name] = style
    return style


def controller_style(name: str) -> CurveStyle:
    """The paper's VIC/TJ/VL style, or the (registered on first use) style of an extra controller."""
    if name in _PAPER_CONTROLLERS:
        return _PAPER_CONTROLLERS[name]
    return _extra_controllers.get(name) or register_controller(name)


# Two runs of the same controller (sim1's poses): shades of VIC's blue, dashes tell them apart.
POSE_STYLES = (CurveStyle(_PAPER_CONTROLLERS["VIC"].color, "-", "pose 1"), CurveStyle("#56B4E9", (0, (4, 2)), "pose 2"))
# Fig. 6's convention: blue = singular value, red = ||r_+||.
SINGULAR_COLOR, SINGULAR_J_COLOR, RISK_COLOR = "#0072B2", "#56B4E9", "#D55E00"


# ---------------------------------------------------------------------------------- regions
REGION_COLORS = {S_O: "#ffffff", S_P: "#f6d7a7", S_BP: "#b8b8b8", S_BO: "#6e6e6e"}
REGION_LABELS = {
    S_P: r"$S_p$: every $\sigma_i \geq \sigma_{\mathrm{thre}}$ ($\Psi = I$)",
    S_BP: r"$S_{B_p}$: some $\sigma_i < \sigma_{\mathrm{thre}}$",
    S_BO: r"$S_{B_o}$: every $\sigma_i < \sigma_{\mathrm{thre}}$",
    S_O: r"$S_o$: no active risk",
}
BOUNDARY_SHADE = "0.88"  # the paper's light grey: the boundary layer S_B = S_Bo u S_Bp
BOUNDARY_LABEL = r"boundary layer $S_B = S_{B_o} \cup S_{B_p}$ (grey)"


def _runs(mask: np.ndarray):
    """(start, stop) index pairs of the True runs of ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return zip(edges[::2], edges[1::2])


def _span(t, s, e):
    dt = t[1] - t[0] if len(t) > 1 else 0.0
    return t[s], (t[e - 1] + dt) - t[s]


def region_strip(ax, t, regions: list[np.ndarray], row_labels: list[str]):
    """One row per run, coloured by the region (eq 25) at each sample; tagged gid "regions"."""
    for row, region in enumerate(regions):
        for name in REGIONS:
            spans = [_span(t, s, e) for s, e in _runs(np.asarray(region) == REGION_INDEX[name])]
            if spans:
                ax.broken_barh(spans, (row + 0.1, 0.8), facecolors=REGION_COLORS[name], edgecolor="none", label=name)
    ax.set_ylim(len(regions), 0)
    ax.set_yticks(np.arange(len(regions)) + 0.5, row_labels)
    ax.tick_params(axis="y", length=0)
    ax.set_gid("regions")


def region_handles():
    from matplotlib.patches import Patch

    return [Patch(facecolor=REGION_COLORS[n], edgecolor="0.4", linewidth=0.5, label=REGION_LABELS[n]) for n in (S_P, S_BP, S_BO, S_O)]


def shade_boundary(ax, t, region) -> bool:
    """Light grey where the run is in the boundary layer S_B (eq 26); True if any."""
    inb = np.isin(np.asarray(region), [REGION_INDEX[S_BO], REGION_INDEX[S_BP]])
    for s, e in _runs(inb):
        t0, w = _span(t, s, e)
        ax.axvspan(t0, t0 + w, color=BOUNDARY_SHADE, lw=0, zorder=0)
    return bool(inb.any())


# ------------------------------------------------------------------------------------- axes
def floored(y, floor: float) -> tuple[np.ndarray, bool]:
    """``y`` with values below ``floor`` (zeros included) raised to it for a log axis; NaN stays a
    gap. Also whether anything was raised, so the figure can say so."""
    y = np.asarray(y, dtype=float)
    low = y < floor  # NaN compares False
    return np.where(low, floor, y), bool(low.any())


def floor_line(ax, floor: float, what: str):
    ax.axhline(floor, color="0.45", lw=0.7, ls=(0, (1, 1.5)), zorder=1,
               label=f"floor {pow10(floor)}: smaller {what}, and 0")


def sci(x: float, digits: int = 3) -> str:
    """A measured ``x`` with ``digits`` significant digits: plain for 0.01 <= |x| < 1e4, else
    mathtext ``a \\times 10^{b}``."""
    if x == 0:
        return "0"
    if 1e-2 <= abs(x) < 1e4:
        return f"{x:#.{digits}g}".rstrip(".")
    m, e = f"{x:.{digits - 1}e}".split("e")
    return f"${m}\\times10^{{{int(e)}}}$"


def pow10(x: float) -> str:
    """A parameter that is a power of ten as ``10^{k}`` (mathtext), anything else as ``sci``."""
    k = math.log10(x) if x > 0 else math.nan
    return f"$10^{{{round(k)}}}$" if math.isfinite(k) and abs(k - round(k)) < 1e-9 else sci(x)


# ------------------------------------------------------------------------------- claims box
_SYMBOLS = {
    "sigma_thre": r"$\sigma_{\mathrm{thre}}$", "sigma_min(J_r)": r"$\sigma_{\mathrm{min}}(J_r)$", "||r+||": r"$\|r_+\|$",
    "S_Bo": r"$S_{B_o}$", "S_Bp": r"$S_{B_p}$", "S_p": r"$S_p$", "S_o": r"$S_o$",
    "J_r": r"$J_r$", "J_phi": r"$J_\varphi$", "b_f": r"$b_f$", "O(dt)": r"$O(\Delta t)$", "dt": r"$\Delta t$",
}
_SYMBOL_RE = re.compile(r"(?<![\w$])(" + "|".join(re.escape(k) for k in sorted(_SYMBOLS, key=len, reverse=True))
                        + r"|1e-\d+)(?![\w$])")


def math_text(s: str) -> str:
    """The JSON's plain symbol names (sigma_thre, S_Bo, ||r+||, 1e-3, ...) as mathtext."""
    return _SYMBOL_RE.sub(lambda m: _SYMBOLS.get(m.group(0)) or f"$10^{{{m.group(0)[2:]}}}$", s)


def format_value(v) -> str:
    """A claim's measured value as the JSON has it: numbers with 3 significant digits, lists,
    dicts as "key: value; ..." where a key ``"name [unit]"`` puts the unit after the value."""
    if isinstance(v, dict):
        parts = []
        for k, x in v.items():
            m = re.fullmatch(r"(.*) \[(.+)\]", str(k))
            name, unit = (m[1], f" {m[2]}") if m else (str(k), "")
            parts.append(f"{math_text(name)}: {format_value(x)}{unit}")
        return "; ".join(parts)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return sci(float(v))
    return math_text(str(v))


CLAIM_LINE_IN = 0.17  # height of one line of text in the claims box
_ROWS_PER_CLAIM = 2.2  # the claim, its measured value, a small gap
_TAG_PT = 30  # the claim's text starts this far right of its PASS/FAIL tag


def claims_height_in(claims: dict) -> float:
    return (_ROWS_PER_CLAIM * len(claims) + 1.3) * CLAIM_LINE_IN + 0.12


def claims_box(ax, claims: dict):
    """The paper's claims as the JSON reports them: PASS/FAIL, the claim and, under it, the
    measured value. The axes is tagged gid "claims", each claim's texts "claim:<i>:tag|text|value"."""
    ax.set_axis_off()
    ax.set_gid("claims")
    rows = _ROWS_PER_CLAIM * len(claims) + 1.3

    def put(text, row, dx_pt, **kw):
        a = ax.annotate(text, (0.0, 1.0 - row / rows), xycoords="axes fraction", xytext=(dx_pt, -3),
                        textcoords="offset points", va="top", annotation_clip=False, **{"fontsize": 7.5, **kw})
        a.set_in_layout(False)  # the box keeps the full width; the text is sized to fit it

    put("The paper's claims on this arm (the numbers of the JSON report)", 0, 4, fontweight="bold", fontsize=8)
    for i, (claim, c) in enumerate(claims.items()):
        ok = bool(c["holds"])
        row = 1.3 + _ROWS_PER_CLAIM * i
        put("PASS" if ok else "FAIL", row, 4, fontweight="bold", color="#1b7837" if ok else "#b2182b", gid=f"claim:{i}:tag")
        put(math_text(claim), row, 4 + _TAG_PT, gid=f"claim:{i}:text")
        if "value" in c:
            put("measured " + format_value(c["value"]), row + 1, 4 + _TAG_PT, gid=f"claim:{i}:value", color="0.2")
    ax.add_patch(_box_frame(ax))


def _box_frame(ax):
    from matplotlib.patches import FancyBboxPatch

    return FancyBboxPatch((0, 0), 1, 1, boxstyle="round,pad=0,rounding_size=0.01", transform=ax.transAxes,
                          facecolor="#f7f7f7", edgecolor="0.7", lw=0.6, zorder=-1, clip_on=False)


# ------------------------------------------------------------------------------------- save
def figure_with_claims(panels_height_in: float, claims: dict, title: str):
    """A full-width figure: ``title``, a sub-figure for the panels (returned) and, under it, the
    claims box across the whole width."""
    from matplotlib.figure import Figure

    box_in = claims_height_in(claims)
    fig = Figure(figsize=(WIDTH_IN, panels_height_in + box_in + 0.35), layout="constrained")
    fig.get_layout_engine().set(w_pad=0.08)  # room for the outside legends' frames (the default 3 pt falls ~2 pt short)
    fig.suptitle(title, fontsize=9)
    panels, bottom = fig.subfigures(2, 1, height_ratios=[panels_height_in, box_in])
    claims_box(bottom.add_subplot(), claims)
    return fig, panels


def region_legend(panels, title: str):
    """The region colours (eq 25) of the strips, under the panels."""
    panels.legend(handles=region_handles(), loc="outside lower center", ncols=4, title=title, title_fontsize=7.5,
                  handlelength=1.6, columnspacing=1.2)


def save(fig, out_dir: Path, stem: str) -> list[Path]:
    """``stem``.png at ``PNG_DPI`` and ``stem``.pdf (vector, TrueType fonts) in ``out_dir``."""
    import matplotlib

    paths = [Path(out_dir) / f"{stem}.png", Path(out_dir) / f"{stem}.pdf"]
    with matplotlib.rc_context(STYLE):
        for p in paths:
            fig.savefig(p, dpi=PNG_DPI, metadata=None if p.suffix == ".png" else {"CreationDate": None})
    return paths


def styled(draw):
    """Run a figure-drawing function under ``STYLE`` (fonts are fixed when artists are made)."""
    import functools

    import matplotlib

    @functools.wraps(draw)
    def wrapper(*a, **kw):
        with matplotlib.rc_context(STYLE):
            return draw(*a, **kw)

    return wrapper
