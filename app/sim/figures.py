"""The paper's Figs. 5-7 from the runs of ``app.sim.paper`` (``riskspace reproduce``).

Each ``simN_figure(metrics, extra)`` takes what ``paper.simN`` returns and gives a
``matplotlib.figure.Figure`` (save it with ``figure_style.save``: PNG + PDF). Every number on a
figure comes from those two arguments: the runs' traces and the JSON's ``claims`` / ``setup``.

* Fig. 5 (sim1): ||r_+|| of two poses, one panel per sigma_thre, log axis; strips show the region
  (eq 25) of each pose over time.
* Fig. 6 (sim2): the singular value (blue) and ||r_+|| (red) near a singularity of J_r (a) and at
  the activation boundary, r_+ ~ 0 (b); grey = boundary layer, as in the paper.
* Fig. 7 (sim3): closest distance, ||r_+|| (log axis) and tracking error, one curve per run in
  ``extra`` styled by controller name (a controller that is not in the paper gets its own,
  labelled, style: ``figure_style.controller_style``).
"""

from __future__ import annotations

from app.sim.figure_style import (
    BOUNDARY_LABEL,
    BOUNDARY_SHADE,
    POSE_STYLES,
    RISK_COLOR,
    SINGULAR_COLOR,
    SINGULAR_J_COLOR,
    CurveStyle,
    controller_style,
    figure_with_claims,
    floor_line,
    floored,
    pow10,
    region_legend,
    region_strip,
    shade_boundary,
    styled,
)

RISK = r"$\|r_+\|$"
RISK_FLOOR = 1e-10  # log axes of ||r_+||: smaller values, and the 0 outside the buffer, drawn here
SINGULAR_FLOOR = 1e-8  # log axes of singular values


def _end_s(trace) -> float:
    """The run's duration: the last sample's time plus one sample period."""
    t = trace["t_s"]
    return float(t[-1] + (t[1] - t[0] if len(t) > 1 else 0.0))


def _grid(fig, heights_in: list[float]):
    return fig.add_gridspec(len(heights_in), 1, height_ratios=heights_in)


def _risk_axis(ax, traces_styles, t_scale: float = 1.0):
    """||r_+|| of each (trace, style) on a log axis, floored at RISK_FLOOR (and said so)."""
    clipped = False
    for tr, st in traces_styles:
        y, c = floored(tr["r_plus_norm"], RISK_FLOOR)
        clipped |= c
        ax.plot(tr["t_s"] * t_scale, y, color=st.color, ls=st.linestyle, label=st.label)
    ax.set_yscale("log")
    if clipped:
        floor_line(ax, RISK_FLOOR, RISK)
    ax.set_ylabel(RISK)


# ------------------------------------------------------------------------------- Fig. 5
@styled
def sim1_figure(metrics: dict, extra: dict):
    """Fig. 5: ||r_+|| of the two poses for each sigma_thre (extra["runs"]: {sigma_thre: [pose runs]})."""
    runs = extra["runs"]
    heights = [1.45, 0.28] * len(runs)
    fig, panels = figure_with_claims(sum(heights) + 0.9, metrics["claims"],
                                     "Simulation 1 (Fig. 5): the risk dynamics of two poses with the same initial risk,\n"
                                     r"one panel per thickness $\sigma_{\mathrm{thre}}$ of the boundary layer")
    gs = _grid(panels, heights)
    first = None
    for i, (sigma_thre, rr) in enumerate(runs.items()):
        ax = panels.add_subplot(gs[2 * i], sharex=first)
        first = first or ax
        _risk_axis(ax, [(r.trace, st) for r, st in zip(rr, POSE_STYLES)], t_scale=1e3)
        ax.set_title(f"({'abcdef'[i]}) " + r"$\sigma_{\mathrm{thre}}$ = " + pow10(sigma_thre), loc="left")
        ax.legend(loc="upper right")
        ax.tick_params(labelbottom=False)
        strip = panels.add_subplot(gs[2 * i + 1], sharex=first)
        region_strip(strip, rr[0].trace["t_s"] * 1e3, [r.trace["region"] for r in rr], [st.label for st in POSE_STYLES])
        strip.tick_params(labelbottom=i == len(runs) - 1)
    strip.set_xlabel("time $t$ [ms]")
    first.set_xlim(0, _end_s(rr[0].trace) * 1e3)
    region_legend(panels, "region (25) of each pose, in the strip under each panel")
    return fig


# ------------------------------------------------------------------------------- Fig. 6
_SIM2_PANELS = (
    ("a", "sigma_r_min", r"$\sigma_{\mathrm{min}}(J_r)$", r"(a) near a singularity of $J_r$: $\|r_+\|$ large, $J_r$ almost singular, the task pushes toward the ball"),
    ("b", "dphi_max", r"$\varphi^{\prime}(r) = \sigma(J_\varphi)$",
     r"(b) at the activation boundary: $r_+ \approx 0$, the task's target inside the ball"),
)


@styled
def sim2_figure(metrics: dict, extra: dict):
    """Fig. 6: blue the singular value, red ||r_+||, grey the boundary layer (extra: {"a": Run, "b": Run})."""
    from matplotlib.patches import Patch

    sigma_thre = metrics["setup"]["sigma_thre"]
    heights = [2.0, 0.16, 2.0, 0.16]
    fig, panels = figure_with_claims(sum(heights) + 1.0, metrics["claims"],
                                     "Simulation 2 (Fig. 6): the arm near a singularity of $J_r$ (a)\n"
                                     "and at the activation boundary of the avoidance (b)")
    gs = _grid(panels, heights)
    first = None
    for i, (key, field, sv_label, title) in enumerate(_SIM2_PANELS):
        tr = extra[key].trace
        t = tr["t_s"]
        ax = panels.add_subplot(gs[2 * i], sharex=first)
        first = first or ax
        shaded = shade_boundary(ax, t, tr["region"])
        sv, c1 = floored(tr[field], SINGULAR_FLOOR)
        sj, c2 = floored(tr["sigma_min"], SINGULAR_FLOOR)
        ax.plot(t, sv, color=SINGULAR_COLOR, label=sv_label + " (left axis)")
        ax.plot(t, sj, color=SINGULAR_J_COLOR, ls=(0, (4, 2)), lw=0.9, label=r"$\sigma_{\mathrm{min}}(J)$, $J = J_\varphi J_r$ (left axis)")
        ax.axhline(sigma_thre, color="k", lw=0.8, ls=(0, (1, 1.5)), label=r"$\sigma_{\mathrm{thre}}$ = " + pow10(sigma_thre) + r" (applies to $\sigma(J)$)")
        if c1 or c2:
            floor_line(ax, SINGULAR_FLOOR, "values")
        ax.set_yscale("log")
        ax.set_ylabel("singular value", color=SINGULAR_COLOR)
        ax.set_title(title, loc="left")
        ax.tick_params(labelbottom=False)
        ax.set_gid(f"panel:{key}")
        ax2 = ax.twinx()
        ax2.set_gid(f"twin:{key}")  # its curves are in the legend of panel:<key>
        _risk_axis(ax2, [(tr, CurveStyle(RISK_COLOR, "-", RISK + " (right axis)"))])
        ax2.yaxis.label.set_color(RISK_COLOR)
        handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
        if shaded:
            handles.append(Patch(facecolor=BOUNDARY_SHADE, label=BOUNDARY_LABEL))
        ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.17, 0.5), borderaxespad=0)
        strip = panels.add_subplot(gs[2 * i + 1], sharex=first)
        region_strip(strip, t, [tr["region"]], ["region"])
        strip.tick_params(labelbottom=i == len(_SIM2_PANELS) - 1)
    strip.set_xlabel("time $t$ [s]")
    first.set_xlim(0, _end_s(tr))
    region_legend(panels, "region (25), in the strip under each panel; gaps in the blue lines: $S_o$, no active pair")
    return fig


# ------------------------------------------------------------------------------- Fig. 7
@styled
def sim3_figure(metrics: dict, extra: dict):
    """Fig. 7: one curve per run in ``extra`` ({controller name: Run}), styled by name."""
    setup = metrics["setup"]
    curves = [(run.trace, controller_style(name)) for name, run in extra.items()]
    fig, panels = figure_with_claims(3 * 1.6 + 0.3, metrics["claims"],
                                     "Simulation 3 (Fig. 7): VIC against the transpose-Jacobian (34) and the velocity-level (35)\n"
                                     "controllers, a ball near the tool, the reference through the ball and back")
    ax_d, ax_r, ax_e = panels.subplots(3, 1, sharex=True)
    for tr, st in curves:
        ax_d.plot(tr["t_s"], tr["min_obstacle_distance_m"] * 100, color=st.color, ls=st.linestyle, label=st.label)
        ax_e.plot(tr["t_s"], tr["tracking_error_m"] * 100, color=st.color, ls=st.linestyle, label=st.label)
    dbar_cm, dm_cm = setup["dbar_C_m"] * 100, setup["d_m_m"] * 100
    ax_d.axhline(dbar_cm, color="0.35", lw=0.8, ls=(0, (1, 1.5)), label=r"buffer $\bar d_C$ = " + f"{dbar_cm:.2f} cm (VIC, TJ)")
    ax_d.axhline(dm_cm, color="0.35", lw=0.8, ls=(0, (6, 2, 1, 2)), label=f"critical distance $d_m$ = {dm_cm:.3g} cm (VL, (36))")
    ax_d.set_ylabel(r"closest distance $\|d_{\mathrm{closest}}\|$ [cm]")
    ax_d.set_title("(a) closest distance between the robot and the obstacle", loc="left")
    _risk_axis(ax_r, curves)
    ax_r.set_title(r"(b) risk $\|r_+\|$ (log axis)", loc="left")
    ax_e.set_ylabel(r"tracking error $\|x_r - x\|$ [cm]")
    ax_e.set_title("(c) tracking error of the end-effector", loc="left")
    ax_e.set_xlabel("time $t$ [s]")
    for ax in (ax_d, ax_r, ax_e):
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), borderaxespad=0)
    for ax in (ax_d, ax_r):
        ax.tick_params(labelbottom=False)
    ax_d.set_xlim(0, max(_end_s(tr) for tr, _ in curves))
    return fig
