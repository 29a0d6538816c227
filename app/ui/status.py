"""What the Status panel says: pure functions from a snapshot (and the drives' status) to HTML.

Kept free of viser so they can be tested, and reused by the replay viewer. They read the typed
:class:`~app.runtime.contracts.Snapshot` (a wire-form dict is read into one first); every field
that needs a tick's result is None before the first one, and says so.
"""

from __future__ import annotations

import html
import math

from app.control.regions import REGION_WORDS
from app.runtime.contracts import Snapshot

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


WAITING_WORDS = "waiting for the first frame"


def as_snapshot(snap) -> Snapshot | None:
    """A :class:`Snapshot` from a Snapshot, its wire form (dict) or nothing (None, ``{}``)."""
    if snap is None or isinstance(snap, Snapshot):
        return snap
    return Snapshot.from_json(snap) if snap else None


def skeleton_words(snap: Snapshot) -> tuple[str, bool]:
    """The tracking state in words, and whether it is an alarm (only a live source gone stale)."""
    sk = snap.skeleton
    if sk.state == "stale":
        age = "no frame yet" if sk.frame_age_s is None else f"last frame {max(0.0, sk.frame_age_s):.2f} s ago"
        return f"STALE — {age}", True
    if sk.state == "waiting" or (sk.state == "simulated" and sk.frames == 0):
        return WAITING_WORDS + (" (the simulated person starts with the run)" if sk.state == "simulated" else ""), False
    if sk.state == "simulated":
        return "simulated person (never stale)", False
    return f"tracking · frame age {fmt(sk.frame_age_s, 's', 2)}", False


def badge_html(snap, paused_word: str = "paused") -> str:
    """The boundary-layer state as a coloured badge, in words a newcomer understands."""
    snap = as_snapshot(snap)
    if snap is None:
        return _box("#868e96", "#fff", "STARTING", "waiting for the first tick of the control loop")
    region = snap.region
    words = snap.region_words or REGION_WORDS.get(region, "")
    if snap.stale_braking and snap.skeleton.state == "waiting":
        return _box("#868e96", "#fff", "WAITING", f"{WAITING_WORDS} from {_e(snap.skeleton.source)}: the arm holds still until a person is seen")
    if snap.stale_braking:
        return _box(ALERT, "#fff", "STOPPED", "no fresh skeleton: the arm brakes to rest and waits for the person to be seen again")
    if snap.fault:
        return _box(ALERT, "#fff", "FAULT", f"{_e(snap.fault)} — the controller answers with a safe hold")
    bg, fg = REGION_COLOURS.get(region, ("#868e96", "#fff"))
    title = f"{REGION_TITLES.get(region, region)} <span style='opacity:.8;font-weight:500'>({_e(region)})</span>"
    extra = "" if snap.running else f" <b>· {paused_word}</b>"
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


def risk_html(snap, max_pairs: int = 8) -> str:
    snap = as_snapshot(snap)
    p = snap.params
    rows = [_row("‖r₊‖", fmt(snap.r_plus_norm, digits=3))]
    d = snap.min_distance_m
    dbar = p.get("dbar_C_m")
    inside = d is not None and dbar is not None and d <= dbar
    rows.append(_row("closest person", f"{fmt(d, 'm')} <span style='color:#868e96'>(buffer d̄_C {fmt(dbar, 'm')})</span>"
                     + (" · <b>inside</b>" if inside else ""), alert=d is not None and d <= 0.0))
    rows.append(_row("closest self", fmt(snap.min_self_distance_m, "m")))
    smin, thre = snap.sigma_min, p.get("sigma_thre")
    if smin is None:
        sig = f"— (no active risk) · σ_thre {fmt(thre)}"
    else:
        rel = "<" if thre is not None and smin < thre else "≥"
        where = "in the boundary layer" if rel == "<" else "outside the boundary layer"
        sig = f"{fmt(smin)} {rel} σ_thre {fmt(thre)} <span style='color:#868e96'>({where})</span>"
    rows.append(_row("σ_min", sig))
    if p.get("ssm"):
        mg, scale = snap.ssm_margin_m, snap.ssm_scale
        words = "—" if mg is None else (f"{fmt(mg, 'm')} · task at {100 * (scale or 0):.0f} %"
                                        + (" · <b>protective stop</b>" if mg < 0 else ""))
        rows.append(_row("SSM margin", words + " <span style='color:#868e96'>(d − S_p, ISO/TS 15066)</span>",
                         alert=mg is not None and mg < 0))
    extra = []
    if snap.b_f not in (None, 1.0):
        extra.append(f"damping ×{fmt(snap.b_f, digits=3)} (33)")
    sat = snap.saturation or {}
    if sat.get("bound") not in (None, "none"):
        who = f" {sat['joint']}" if sat.get("joint") is not None else ""
        extra.append(f"{sat['bound']} limit{who}: task ×{sat.get('task_scale', 1):.2f}"
                     + (f", avoidance ×{sat.get('avoidance_scale', 1):.2f}" if sat.get("avoidance_scale", 1) < 1 else ""))
    elif snap.saturated:
        extra.append("acceleration limited")
    if extra:
        rows.append(_row("law", ", ".join(extra)))
    active = sorted((a for a in (snap.active or ()) if math.isfinite(a.r)), key=lambda a: -a.r)
    head = _section(f"active pairs ({len(active)})")
    if not active:
        body = "<div style='font-size:.85em;color:#868e96'>none: nothing inside its buffer</div>"
    else:
        kinds = {0: "person", 1: "self", 2: "joint limit", 3: "joint limit"}
        trs = ["<tr style='color:#868e96'><td>pair</td><td>kind</td><td style='text-align:right'>r_i</td>"
               "<td style='text-align:right'>r₊</td></tr>"]
        for a in active[:max_pairs]:
            trs.append(f"<tr><td style='font-family:monospace;font-size:.9em'>{_e(a.label)}</td>"
                       f"<td>{kinds.get(a.kind, '?')}</td><td style='text-align:right'>{a.r:.3f}</td>"
                       f"<td style='text-align:right'>{fmt(a.r_plus, digits=2)}</td></tr>")
        if len(active) > max_pairs:
            trs.append(f"<tr><td colspan=4 style='color:#868e96'>… and {len(active) - max_pairs} more</td></tr>")
        body = "<table style='font-size:.8em;width:100%;border-collapse:collapse'>" + "".join(trs) + "</table>"
    return _section("risk") + _table(rows) + head + body


def system_html(snap, measured_rate_hz: float | None = None, drive_status: dict | None = None,
                drives_configured: bool = False, show_drives: bool = True, scene_tick: int | None = None) -> str:
    snap = as_snapshot(snap)
    loop = snap.loop
    rows = []
    rate = loop.get("rate_hz")
    meas = f" · measured {measured_rate_hz:.0f} Hz" if measured_rate_hz else ""
    ticks = loop.get("ticks") or 0
    over = loop.get("overruns") or 0
    pct = f" ({100.0 * over / ticks:.1f} %)" if ticks else ""
    rows.append(_row("loop", f"{fmt(rate, 'Hz', 4)}{meas}"))
    if scene_tick is not None:
        rows.append(_row("scene", f"scene tick {int(scene_tick)} <span style='color:#868e96'>(t = {snap.t_s:.2f} s: the "
                                  "tick the 3D view, this panel and the badge are drawn from)</span>"))
    rows.append(_row("overruns", f"{over}{pct}", alert=ticks > 0 and over / ticks > 0.01))
    if "tick_us_p99" in loop:
        rows.append(_row("timing", f"tick p50 {loop.get('tick_us_p50', 0):.0f} µs, p99 {loop.get('tick_us_p99', 0):.0f} µs · "
                                   f"jitter p99 {loop.get('jitter_us_p99', 0):.0f} µs"))
    if loop.get("process") or loop.get("priority"):
        rows.append(_row("process", _e(" · ".join(str(x) for x in (loop.get("process"), loop.get("priority")) if x))))
    sk = snap.skeleton
    nb = len(sk.bodies)
    rows.append(_row("skeleton", f"{_e(sk.source)} · {nb} {'person' if nb == 1 else 'people'} · {sk.frames} frames"))
    words, alarm = skeleton_words(snap)
    if alarm:
        rows.append(_row("tracking", f"<span style='background:{ALERT};color:#fff;padding:1px 6px;border-radius:4px'>"
                                     f"{_e(words)}</span>", alert=True))
    else:
        rows.append(_row("tracking", _e(words)))
        if sk.frame_age_s is not None:
            rows.append(_row("frame age", fmt(max(0.0, sk.frame_age_s), "s", 2)))
    rej = sk.rejected
    if rej.get("rejected"):
        rows.append(_row("rejected frames", f"{rej['rejected']} <span style='color:#868e96'>{_e(rej.get('last_message') or '')}</span>",
                         alert=True))
    rec = snap.recording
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
    rows.append(_row("controller", f"{_e(snap.controller)} · task {_e(snap.task)} · "
                                   f"scenario {_e(snap.scenario or '—')}"))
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


def status_html(snap, measured_rate_hz=None, drive_status=None, drives_configured=False, show_drives=True,
                scene_tick: int | None = None) -> str:
    snap = as_snapshot(snap)
    if snap is None:
        return "<div style='color:#868e96'>waiting for the engine…</div>"
    return (risk_html(snap) + system_html(snap, measured_rate_hz, drive_status, drives_configured, show_drives, scene_tick))


def starting_html(what: str, elapsed_s: float) -> str:
    """The badge while the engine starts (before the first snapshot)."""
    return (f"<div style='background:#868e96;color:#fff;border-radius:8px;padding:8px 10px;margin:2px 0 6px 0'>"
            f"<div style='font-weight:700;font-size:1.05em;letter-spacing:.3px'>STARTING… {elapsed_s:.0f} s</div>"
            f"<div style='font-size:.85em;line-height:1.25em'>{_e(what)}</div></div>")


def run_line_html(snap, armed: bool) -> str:
    """The line under STOP: running or paused, t, the controller, the arm, tracking, recording."""
    if snap is None:
        return ""
    state = "running" if snap.running else "paused"
    parts = [f"<b>{state}</b>", f"t = {snap.t_s:.1f} s", f"controller {_e(str(snap.controller))}",
             "<span style='color:#c92a2a;font-weight:700'>DRIVES ARMED</span>" if armed else "simulated arm"]
    if snap.skeleton.state == "stale":  # a live source gone quiet; never a simulated person, never before a first frame
        parts.append("<span style='background:#c92a2a;color:#fff;padding:0 5px;border-radius:3px;font-weight:700'>SKELETON STALE</span>")
    elif snap.skeleton.state == "waiting":
        parts.append("<span style='color:#868e96'>waiting for the first frame</span>")
    if snap.recording.get("active"):
        parts.append("<span style='color:#c92a2a'>● REC</span>")
    return "<div style='font-size:.85em;color:#495057;padding:0 2px 4px'>" + " · ".join(p for p in parts if p) + "</div>"
