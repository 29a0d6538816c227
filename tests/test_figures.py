"""The paper's figures (riskspace reproduce): print resolution + PDF, mathtext, legends and
explained shading on every panel, log axes with stated floors, and a claims box that shows the
numbers of the JSON report (checked on the matplotlib Figure objects, not only the files)."""

import json
import re
from dataclasses import replace

import numpy as np
import pytest
from matplotlib.text import Text
from PIL import Image

from app.sim import figure_style, paper
from app.sim.figure_style import (
    BOUNDARY_LABEL,
    BOUNDARY_SHADE,
    REGION_LABELS,
    controller_style,
    floored,
    format_value,
    math_text,
)

RISK = r"$\|r_+\|$"


@pytest.fixture(scope="module")
def robot():
    from app.robot.model import RobotModel

    return RobotModel()


@pytest.fixture(scope="module")
def runs(robot):
    """Short runs of each simulation (the figures do not depend on the duration)."""
    return {
        "sim1": paper.sim1(robot, duration_s=0.06),
        "sim2": paper.sim2(robot, duration_s=0.3),
        "sim3": paper.sim3(robot, duration_s=0.8),
    }


def _draw(name, metrics, extra):
    return paper.SIMS[name][1](metrics, extra)


@pytest.fixture(scope="module")
def figs(runs):
    return {name: _draw(name, paper.json_clean(m), extra) for name, (m, extra) in runs.items()}


def _all_legends(fig):
    out, stack = [], [fig]
    while stack:
        f = stack.pop()
        out += list(f.legends) + [ax.get_legend() for ax in f.axes if ax.get_legend() is not None]
        stack += list(f.subfigs)
    return out


def _legend_texts(legend) -> set[str]:
    return {t.get_text() for t in legend.get_texts()} if legend is not None else set()


def _labelled(ax) -> set[str]:
    artists = list(ax.get_lines()) + list(ax.collections) + list(ax.patches)
    return {a.get_label() for a in artists if a.get_label() and not a.get_label().startswith("_")}


def _is_twin(ax) -> bool:
    return (ax.get_gid() or "").startswith("twin:")


def _twin_parent(fig, twin):
    """A twin axes' curves are in the legend of its panel (gid twin:<key> -> panel:<key>)."""
    return next(a for a in fig.axes if a.get_gid() == "panel:" + twin.get_gid().split(":", 1)[1])


# ------------------------------------------------------------------------------------- files
def test_reproduce_writes_png_at_print_resolution_and_pdf(tmp_path, monkeypatch, robot, runs):
    monkeypatch.setitem(paper.SIMS, "sim2", (lambda robot=None: runs["sim2"], paper.SIMS["sim2"][1]))
    paper.reproduce("sim2", tmp_path, robot)
    m = json.loads((tmp_path / "sim2.json").read_text())
    assert m["figures"] == ["sim2.png", "sim2.pdf"]
    with Image.open(tmp_path / "sim2.png") as im:
        dpi_x, dpi_y = im.info["dpi"]  # the PNG's pHYs chunk
        assert min(dpi_x, dpi_y) >= 150
        assert im.size[0] == pytest.approx(figure_style.WIDTH_IN * dpi_x, abs=2)  # really rendered at that dpi
        assert im.size[0] >= 1000
    pdf = (tmp_path / "sim2.pdf").read_bytes()
    assert pdf.startswith(b"%PDF") and b"/Type /Page" in pdf
    assert b"/Subtype /Type3" not in pdf  # fonts embedded as TrueType, not Type 3 bitmaps


# -------------------------------------------------------------------------------------- axes
def test_risk_axes_are_log_and_floors_are_stated(figs):
    for name, fig in figs.items():
        risk_axes = [ax for ax in fig.axes if RISK in ax.get_ylabel()]
        assert risk_axes, name
        for ax in risk_axes:
            assert ax.get_yscale() == "log", (name, ax.get_title())
            ys = np.concatenate([ln.get_ydata() for ln in ax.get_lines()])
            ys = ys[np.isfinite(ys)]
            assert ys.min() > 0  # nothing silently dropped by the log axis
            legend = _twin_parent(fig, ax).get_legend() if _is_twin(ax) else ax.get_legend()
            floor = [t for t in _legend_texts(legend) if t.startswith("floor") and RISK in t]
            raw_zero = ys.min() <= paper.figures.RISK_FLOOR  # data raised to the floor -> the legend says so
            assert bool(floor) == raw_zero, (name, floor)
    assert len([ax for ax in figs["sim1"].axes if RISK in ax.get_ylabel()]) == len(paper.SIM1_SIGMAS)
    sv = [ax for ax in figs["sim2"].axes if ax.get_ylabel() == "singular value"]
    assert len(sv) == 2 and all(ax.get_yscale() == "log" for ax in sv)


def test_sim3_risk_zeros_are_floored_not_hidden(runs, figs):
    _, extra = runs["sim3"]
    ax = next(a for a in figs["sim3"].axes if RISK in a.get_ylabel())
    for line, (name, run) in zip(ax.get_lines(), extra.items()):
        raw = run.trace["r_plus_norm"]
        assert line.get_label() == controller_style(name).label
        assert np.allclose(line.get_ydata(), np.maximum(raw, paper.figures.RISK_FLOOR))
    assert any((run.trace["r_plus_norm"] == 0).any() for run in extra.values())  # the floor is exercised


def test_every_panel_has_a_legend_and_its_shading_is_explained(figs):
    for name, fig in figs.items():
        fig_texts = set().union(*(_legend_texts(lg) for lg in _all_legends(fig)))
        for ax in fig.axes:
            gid = ax.get_gid()
            if gid == "claims":
                continue
            labelled = _labelled(ax)
            assert labelled, (name, gid, ax.get_title())
            if gid == "regions":  # region strips: the figure's region legend names each colour
                assert {REGION_LABELS[r] for r in labelled} <= fig_texts, name
                continue
            legend = _twin_parent(fig, ax).get_legend() if _is_twin(ax) else ax.get_legend()
            assert legend is not None, (name, ax.get_title())
            assert labelled <= _legend_texts(legend), (name, labelled - _legend_texts(legend))
            shaded = [p for p in ax.patches if np.allclose(p.get_facecolor()[:3], [float(BOUNDARY_SHADE)] * 3)]
            if shaded:
                assert BOUNDARY_LABEL in _legend_texts(legend), name


def test_labels_are_mathtext_with_units(figs):
    for name, fig in figs.items():
        texts = [t.get_text() for t in fig.findobj(Text)]
        assert not any("||r+||" in t or "sigma_thre" in t or "phi'" in t for t in texts), name
        xlabels = [ax.get_xlabel() for ax in fig.axes if ax.get_xlabel()]
        assert xlabels and all(re.search(r"\[(m?s)\]$", x) for x in xlabels), (name, xlabels)
    ylabels = {ax.get_ylabel() for ax in figs["sim3"].axes}
    assert r"closest distance $\|d_{\mathrm{closest}}\|$ [cm]" in ylabels and r"tracking error $\|x_r - x\|$ [cm]" in ylabels
    sim2_texts = set().union(*(_legend_texts(lg) for lg in _all_legends(figs["sim2"])))
    assert any(t.startswith(r"$\varphi^{\prime}(r) = \sigma(J_\varphi)$") for t in sim2_texts)
    titles = [ax.get_title(loc="left") for ax in figs["sim1"].axes if RISK in ax.get_ylabel()]
    assert titles == [f"({c}) " + r"$\sigma_{\mathrm{thre}}$ = " + f"$10^{{{k}}}$" for c, k in zip("abc", (-1, -3, -5))]


# ---------------------------------------------------------------------------------- claims box
_SCI = re.compile(r"\$(-?\d+(?:\.\d+)?)\\times10\^\{(-?\d+)\}\$|\$10\^\{(-?\d+)\}\$|(-?\d+(?:\.\d+)?)")


def _numbers(text: str) -> list[float]:
    out = []
    for mant, exp, pow_only, plain in _SCI.findall(text):
        out.append(float(mant) * 10.0 ** int(exp) if mant else 10.0 ** int(pow_only) if pow_only else float(plain))
    return out


def _leaves(v) -> list:
    if isinstance(v, dict):
        return [x for k in v for x in _leaves(v[k])]
    if isinstance(v, list):
        return [x for e in v for x in _leaves(e)]
    return [v] if isinstance(v, (int, float)) and not isinstance(v, bool) else []


def _claim_texts(fig, i):
    by_gid = {t.get_gid(): t.get_text() for t in fig.findobj(Text) if t.get_gid()}
    return by_gid[f"claim:{i}:tag"], by_gid[f"claim:{i}:text"], by_gid.get(f"claim:{i}:value")


def _check_box(fig, claims):
    for i, (claim, c) in enumerate(claims.items()):
        tag, text, value = _claim_texts(fig, i)
        assert tag == ("PASS" if c["holds"] else "FAIL"), claim
        assert text == math_text(claim), (claim, text)
        assert value.startswith("measured ")
        shown = _numbers(value)
        for x in _leaves(c["value"]):  # each measured number, to the 3 digits shown
            k = next((j for j, y in enumerate(shown) if (y == x if isinstance(x, int) else y == pytest.approx(x, rel=5e-3, abs=1e-300))), None)
            assert k is not None, (claim, x, value)
            shown.pop(k)
    with pytest.raises(KeyError):
        _claim_texts(fig, len(claims))  # one line per claim, no more


def test_claims_box_shows_the_json_numbers(runs, figs, tmp_path):
    for name, (metrics, _) in runs.items():
        claims = json.loads(json.dumps(paper.json_clean(metrics), allow_nan=False))["claims"]  # as the JSON file has them
        assert all("value" in c for c in claims.values()), name  # every claim carries its measured value
        _check_box(figs[name], claims)


def test_claims_box_is_drawn_from_the_metrics_given(runs):
    metrics, extra = runs["sim3"]
    m = json.loads(json.dumps(paper.json_clean(metrics)))
    first = next(iter(m["claims"]))
    m["claims"][first] = {"holds": not m["claims"][first]["holds"], "value": {"max ||r+|| of VIC, TJ, VL": [7.77e-7, 0.0123, 0.456]}}
    fig = _draw("sim3", m, extra)
    _check_box(fig, m["claims"])
    assert _claim_texts(fig, 0)[0] == ("PASS" if m["claims"][first]["holds"] else "FAIL")


# -------------------------------------------------------------------------------- controllers
def test_controller_curves_come_from_the_runs_with_one_style_per_name(runs):
    metrics, extra = runs["sim3"]
    m = paper.json_clean(metrics)
    more = {**extra, "qp_extra": replace(extra["VL"])}  # one more extra controller's run (sim3 has cbf already)
    fig, again = _draw("sim3", m, more), _draw("sim3", m, more)
    style = controller_style("qp_extra")
    assert style.label.endswith("(not in the paper)")
    assert style.color not in {controller_style(n).color for n in ("VIC", "TJ", "VL")}
    data_axes = [ax for ax in fig.axes if ax.get_gid() != "claims"]
    assert len(data_axes) == 3
    for f in (fig, again):
        for ax in (a for a in f.axes if a.get_gid() != "claims"):
            by_label = {ln.get_label(): ln for ln in ax.get_lines()}
            for name in more:
                st = controller_style(name)
                assert by_label[st.label].get_color() == st.color and by_label[st.label].get_linestyle() is not None
            assert style.label in _legend_texts(ax.get_legend())
    # the paper's three keep their colours in every figure; sim1's poses are VIC's blue
    assert controller_style("VIC").color == figure_style.POSE_STYLES[0].color


# ----------------------------------------------------------------------------------- helpers
def test_floored_raises_zeros_and_keeps_gaps():
    y, clipped = floored([0.0, 1e-12, 1e-3, np.nan], 1e-10)
    assert clipped and np.array_equal(y[:3], [1e-10, 1e-10, 1e-3]) and np.isnan(y[3])
    assert floored([1e-3, np.nan], 1e-10)[1] is False


def test_math_text_and_values():
    assert math_text("sigma_thre = 1e-1 never re-enters S_p") == r"$\sigma_{\mathrm{thre}}$ = $10^{-1}$ never re-enters $S_p$"
    assert math_text("converges to S_Bo (or S_o), ||r+|| up to O(dt)") == (
        r"converges to $S_{B_o}$ (or $S_o$), $\|r_+\|$ up to $O(\Delta t)$")
    assert math_text("S_pose dt2") == "S_pose dt2"  # only whole symbols
    assert format_value({"min distance of VIC, TJ [cm]": [33.766, 29.0]}) == "min distance of VIC, TJ: [33.8, 29.0] cm"
    assert format_value({"max ||r+||": 1.5368e-3, "final region": "S_Bo", "n": 4}) == (
        r"max $\|r_+\|$: $1.54\times10^{-3}$; final region: $S_{B_o}$; n: 4")


def test_nothing_is_cut_off_and_claim_lines_do_not_overlap(figs):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    for name, fig in figs.items():
        FigureCanvasAgg(fig).draw()
        r = fig.canvas.get_renderer()
        inside = fig.bbox.padded(1.0)
        texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text()]
        for artist in texts + _all_legends(fig):
            box = artist.get_window_extent(r)
            assert inside.contains(box.x0, box.y0) and inside.contains(box.x1, box.y1), (name, getattr(artist, "get_text", str)())
        lines = [t.get_window_extent(r) for t in texts if (t.get_gid() or "").startswith("claim:")]
        for i, a in enumerate(lines):
            for b in lines[i + 1:]:
                assert not a.overlaps(b), name
