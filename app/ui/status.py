"""What the Status panel says: pure functions from a snapshot (and the drives' status) to HTML.

Kept free of viser so they can be tested, and reused by the replay viewer. Every key of the
snapshot may be missing before the first tick: nothing here indexes blindly.
"""

from __future__ import annotations

import html
import math

from app.control.regions import REGION_WORDS

REGION_COLOURS = {  # (background, text)
    "S_o": ("#2f9e44", "#fff"),
    "S_Bo": ("#f59f00", "#222"),
    "S_Bp": ("#e8590c", "#fff"),
    "S_p": ("#c92a2a", "#fff"),
}
REGION_TITLES = {
    "S_o": "FREE",
    "S_Bo": "BOUNDARY LAYER",
    "S_Bp": "PARTLY AVOIDING",
    "S_p": "AVOIDING",
}
ALERT = "#c92a2a"


def _e(x) -> str:
    return html.escape(str(x))


def fmt(x, unit: str = "", digits: int = 3, none: str = "—") -> str:
    if x is None:
        return none
    try:
        v = float(x)
    except (TypeError, ValueError):
        return _e(x)
    if not math.isfinite(v):
        return none
    s = f"{v:.{digits}g}"
    return f"{s} {unit}".rstrip()


def badge_html(snap: dict, paused_word: str = "paused") -> str:
    """The boundary-layer state as a coloured badge, in words a newcomer understands."""
    if not snap:
        return _box("#868e96", "#fff", "STARTING", "waiting for the first tick of the control loop")
    region = snap.get("region", "S_o")
    words = snap.get("region_words") or REGION_WORDS.get(region, "")
    if snap.get("stale_braking"):
        return _box(ALERT, "#fff", "STOPPED", "no fresh skeleton: the arm brakes to rest and waits for the person to be seen again")
    if snap.get("fault"):
        return _box(ALERT, "#fff", "FAULT", f"{snap['fault']} — the controller answers with a safe hold")
    bg, fg = REGION_COLOURS.get(region, ("#868e96", "#fff"))
    title = f"{REGION_TITLES.get(region, region)} <span style='opacity:.8;font-weight:500'>({_e(region)})</span>"
    extra = "" if snap.get("running", True) else f" <b>· {paused_word}</b>"
    return _box(bg, fg, title, _e(words) + extra, escape_title=False)


def _box(bg: str, fg: str, title: str, text: str, escape_title: bool = True) -> str:
    t = _e(title) if escape_title else title
    return (f"<div style='background:{bg};color:{fg};border-radius:8px;padding:8px 10px;margin:2px 0 6px 0'>"
            f"<div style='font-weight:700;font-size:1.05em;letter-spacing:.3px'>{t}</div>"
            f"<div style='font-size:.85em;line-height:1.25em'>{text}</div></div>")


def _row(label: str, value: str, alert: bool = False) -> str:
    style = f" style='color:{ALERT};font-weight:700'" if alert else ""
    return (f"<tr><td style='color:#868e96;padding:1px 8px 1px 0;white-space:nowrap;vertical-align:top'>{_e(label)}</td>"
            f"<td{style}>{value}</td></tr>")


def _table(rows: list[str]) -> str:
    return "<table style='font-size:.85em;border-collapse:collapse;width:100%'>" + "".join(rows) + "</table>"


def _section(title: str) -> str:
    return f"<div style='font-weight:600;font-size:.8em;color:#495057;margin:8px 0 2px 0;text-transform:uppercase'>{_e(title)}</div>"


def risk_html(snap: dict, max_pairs: int = 8) -> str:
    p = snap.get("params") or {}
    rows = [_row("‖r₊‖", fmt(snap.get("r_plus_norm"), digits=3))]
    d = snap.get("min_distance_m")
    dbar = p.get("dbar_C_m")
    inside = d is not None and dbar is not None and d <= dbar
    rows.append(_row("closest person", f"{fmt(d, 'm')} <span style='color:#868e96'>(buffer d̄_C {fmt(dbar, 'm')})</span>"
                     + (" · <b>inside</b>" if inside else ""), alert=d is not None and d <= 0.0))
    rows.append(_row("closest self", fmt(snap.get("min_self_distance_m"), "m")))
    smin, thre = snap.get("sigma_min"), p.get("sigma_thre")
    if smin is None:
        sig = f"— (no active risk) · σ_thre {fmt(thre)}"
    else:
        rel = "<" if thre is not None and smin < thre else "≥"
        where = "in the boundary layer" if rel == "<" else "outside the boundary layer"
        sig = f"{fmt(smin)} {rel} σ_thre {fmt(thre)} <span style='color:#868e96'>({where})</span>"
    rows.append(_row("σ_min", sig))
    if p.get("ssm"):
        mg, scale = snap.get("ssm_margin_m"), snap.get("ssm_scale")
        words = "—" if mg is None else (f"{fmt(mg, 'm')} · task at {100 * (scale or 0):.0f} %"
                                        + (" · <b>protective stop</b>" if mg < 0 else ""))
        rows.append(_row("SSM margin", words + " <span style='color:#868e96'>(d − S_p, ISO/TS 15066)</span>",
                         alert=mg is not None and mg < 0))
    extra = []
    if snap.get("b_f") not in (None, 1.0):
        extra.append(f"damping ×{fmt(snap.get('b_f'), digits=3)} (33)")
    sat = snap.get("saturation") or {}
    if sat.get("bound") not in (None, "none"):
        who = f" {sat['joint']}" if sat.get("joint") is not None else ""
        extra.append(f"{sat['bound']} limit{who}: task ×{sat.get('task_scale', 1):.2f}"
                     + (f", avoidance ×{sat.get('avoidance_scale', 1):.2f}" if sat.get("avoidance_scale", 1) < 1 else ""))
    elif snap.get("saturated"):
        extra.append("acceleration limited")
    if extra:
        rows.append(_row("law", ", ".join(extra)))
    active = [a for a in (snap.get("active") or []) if a.get("r") is not None]
    active.sort(key=lambda a: -a["r"])
    head = _section(f"active pairs ({len(active)})")
    if not active:
        body = "<div style='font-size:.85em;color:#868e96'>none: nothing inside its buffer</div>"
    else:
        kinds = {0: "person", 1: "self", 2: "joint limit", 3: "joint limit"}
        trs = ["<tr style='color:#868e96'><td>pair</td><td>kind</td><td style='text-align:right'>r_i</td>"
               "<td style='text-align:right'>r₊</td></tr>"]
        for a in active[:max_pairs]:
            trs.append(f"<tr><td style='font-family:monospace;font-size:.9em'>{_e(a.get('pair', '?'))}</td>"
                       f"<td>{kinds.get(a.get('kind'), '?')}</td><td style='text-align:right'>{a['r']:.3f}</td>"
                       f"<td style='text-align:right'>{fmt(a.get('r_plus'), digits=2)}</td></tr>")
        if len(active) > max_pairs:
            trs.append(f"<tr><td colspan=4 style='color:#868e96'>… and {len(active) - max_pairs} more</td></tr>")
        body = "<table style='font-size:.8em;width:100%;border-collapse:collapse'>" + "".join(trs) + "</table>"
    return _section("risk") + _table(rows) + head + body


def system_html(snap: dict, measured_rate_hz: float | None = None, drive_status: dict | None = None,
                drives_configured: bool = False, show_drives: bool = True) -> str:
    loop = snap.get("loop") or {}
    rows = []
    rate = loop.get("rate_hz")
    meas = f" · measured {measured_rate_hz:.0f} Hz" if measured_rate_hz else ""
    ticks = loop.get("ticks") or 0
    over = loop.get("overruns") or 0
    pct = f" ({100.0 * over / ticks:.1f} %)" if ticks else ""
    rows.append(_row("loop", f"{fmt(rate, 'Hz', 4)}{meas}"))
    rows.append(_row("overruns", f"{over}{pct}", alert=ticks > 0 and over / ticks > 0.01))
    if "tick_us_p99" in loop:
        rows.append(_row("timing", f"tick p50 {loop.get('tick_us_p50', 0):.0f} µs, p99 {loop.get('tick_us_p99', 0):.0f} µs · "
                                   f"jitter p99 {loop.get('jitter_us_p99', 0):.0f} µs"))
    if loop.get("process") or loop.get("priority"):
        rows.append(_row("process", _e(" · ".join(str(x) for x in (loop.get("process"), loop.get("priority")) if x))))
    sk = snap.get("skeleton") or {}
    age = sk.get("frame_age_s")
    if isinstance(age, (int, float)):
        age = max(0.0, float(age))  # the loop stamps frames a tick ahead of the snapshot at times
    stale = bool(sk.get("stale"))
    bodies = sk.get("bodies")
    nb = len(bodies) if isinstance(bodies, (list, tuple)) else (bodies or 0)
    rows.append(_row("skeleton", f"{_e(sk.get('source', '?'))} · {nb} {'person' if nb == 1 else 'people'} · "
                                 f"{sk.get('frames', 0)} frames"))
    if stale:
        age_s = "no frame yet" if age is None else f"last frame {age:.2f} s ago"
        rows.append(_row("tracking", f"<span style='background:{ALERT};color:#fff;padding:1px 6px;border-radius:4px'>"
                                     f"STALE — {age_s}</span>", alert=True))
    else:
        rows.append(_row("frame age", fmt(age, "s", 2)))
    rej = sk.get("rejected") or {}
    if rej.get("rejected"):
        rows.append(_row("rejected frames", f"{rej['rejected']} <span style='color:#868e96'>{_e(rej.get('last_message') or '')}</span>",
                         alert=True))
    rec = snap.get("recording") or {}
    if rec.get("active"):
        rows.append(_row("recording", f"<span style='color:{ALERT}'>● REC</span> {_e(rec.get('path', ''))} · {rec.get('messages', 0)} msgs"))
    elif rec.get("error"):
        rows.append(_row("recording", f"stopped: {_e(rec['error'])}", alert=True))
    elif rec.get("path"):
        rows.append(_row("recording", f"off · last {_e(rec.get('path'))}"))
    else:
        rows.append(_row("recording", "off"))
    if show_drives:
        rows.append(_row("drives", drive_summary(drive_status, drives_configured)))
    rows.append(_row("controller", f"{_e(snap.get('controller', '?'))} · task {_e(snap.get('task', '?'))} · "
                                   f"scenario {_e(snap.get('scenario') or '—')}"))
    return _section("system") + _table(rows)


def drive_summary(st: dict | None, configured: bool) -> str:
    if not configured:
        return "not configured (riskspace serve --drives FILE.toml)"
    if st is None:
        return "waiting for status…"
    if st.get("_error"):
        return f"<span style='color:{ALERT};font-weight:700'>not answering: {_e(st['_error'])}</span>"
    if st.get("armed"):
        return f"<span style='color:{ALERT};font-weight:700'>ARMED — streaming to the drives</span>"
    from app.ui.drives import stop_text

    cause = stop_text(st)
    s = _e(st.get("state") or "disarmed")
    return s + (f" · last stop: {_e(cause)}" if cause else "")


def status_html(snap: dict, measured_rate_hz=None, drive_status=None, drives_configured=False, show_drives=True) -> str:
    if not snap:
        return "<div style='color:#868e96'>waiting for the engine…</div>"
    return risk_html(snap) + system_html(snap, measured_rate_hz, drive_status, drives_configured, show_drives)
