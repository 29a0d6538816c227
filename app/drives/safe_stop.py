"""The safe stop, every axis at once: ``V0`` to every drive of every port, then rest, then ``DI``.

One non-blocking write per port and every port written before any answer is read, so a silent
drive or a dead port delays no other axis (it decelerates with its own DEC); the confirmations of
all ports are then read together, the stop waits until ``GN`` reads ~0 (or the stopping time has
passed), then ``DI`` where ``disable_on_stop``, again on all ports at once. Best effort: every
failure is reported per joint, none raises. :func:`safe_stop` is the hardware's ``on_deactivate``.
"""

from __future__ import annotations

import select
import time
from collections import deque

from app.drives.interlocks import StopCause
from app.drives.protocol.errors import DriveError, PortLost
from app.drives.protocol.framing import ASYNC_ANSWERS, OK, AnswerMode, command_bytes, format_command

STOP_TIMEOUT_S = 0.05  # confirmations of the stop's V0 / DI (they delay nothing: every port already has its V0)
SENT_UNCONFIRMED = "sent (answer mode 1: not confirmed)"


def stop_time(config) -> float:
    """How long the slowest axis may take from full speed to rest, with a margin [s]."""
    if not config.drives:
        return 0.5
    return max(d.max_speed_rad_s / d.max_decel_rad_s2 for d in config.drives) * 1.5 + 0.25


def wait_until(clock, t: float):
    """Sleep until ``t`` on ``clock`` (in short steps: the clock is injectable)."""
    while True:
        left = t - clock()
        if left <= 0:
            return
        time.sleep(min(left, 0.005))


def safe_stop(hw, cause: StopCause, timeline: list) -> dict:
    """Every axis at once: ``V0`` to every drive of every port, one non-blocking write per port
    and all ports written before any answer is read, so a silent drive or a stuck port delays
    no other axis. Then the confirmations of all ports together, the rest (``GN`` ~ 0, one
    query per port and round, all ports in parallel; an axis whose ``V0`` was not confirmed
    gets the whole stopping time), then ``DI`` where configured, again on all ports at once.
    Best effort: every failure is reported per joint, none raises. ``timeline`` gets
    ``{"t", "event", "joint"}`` entries (streamer clock)."""
    clock = hw.clock
    confirm_s = max(STOP_TIMEOUT_S, hw.config.stream.answer_timeout_s)
    report = {a.cfg.joint: {"V0": None, "rest": None, "DI": None} for a in hw.axes}
    dead = {cause.port} if cause.kind == "port_lost" and cause.port else set()
    for a in hw.axes:
        a.drive.timeout_s = confirm_s

    # 1. V0 everywhere, then its confirmations (answers of a cycle cut short come first: skipped)
    waits = _send_all(hw, "V", 0, "V0", [(ln, list(ln.axes)) for ln in hw.lines], dead, report, timeline, skip_due=True)
    _await_all(hw, waits, clock() + confirm_s, "V0", dead, report, timeline, confirm_s)
    moving = [(ln, a) for ln in hw.lines for a in ln.axes
              if ln.port not in dead and report[a.cfg.joint]["V0"] in ("ok", SENT_UNCONFIRMED)]
    unconfirmed = [(ln, a) for ln in hw.lines for a in ln.axes
                   if ln.port not in dead and report[a.cfg.joint]["V0"] not in ("ok", SENT_UNCONFIRMED)]

    # 2. rest: GN ~ 0, or the stopping time
    deadline = clock() + stop_time(hw.config)
    while moving and clock() < deadline:
        _poll_rest(hw, moving, dead, report, timeline)
        if moving:
            wait_until(hw.clock, min(deadline, clock() + 0.005))
    for ln, a in moving:
        report[a.cfg.joint]["rest"] = "port lost" if ln.port in dead else f"still moving after {stop_time(hw.config):.2f} s"
    if unconfirmed:  # no speed to watch: give them the whole stopping time
        wait_until(hw.clock, deadline)
        for _, a in unconfirmed:
            report[a.cfg.joint]["rest"] = "unknown (V0 not confirmed)"

    # 3. DI where configured, all ports at once
    for a in hw.axes:
        if not a.cfg.disable_on_stop:
            report[a.cfg.joint]["DI"] = "kept enabled (disable_on_stop = false)"
    targets = [(ln, [a for a in ln.axes if a.cfg.disable_on_stop]) for ln in hw.lines]
    waits = _send_all(hw, "DI", None, "DI", targets, dead, report, timeline, skip_due=False)
    _await_all(hw, waits, clock() + confirm_s, "DI", dead, report, timeline, confirm_s)

    # 4. final positions for the status (best effort; not from lines that stopped answering)
    quiet = {ln.port for ln, _ in unconfirmed}
    for ln in hw.lines:
        if ln.port in dead or ln.port in quiet:
            continue
        for a in ln.axes:
            try:
                c = a.drive.position()
            except DriveError:
                continue
            with hw.lock:
                a.counts_meas, a.q_meas, a.meas_t = c, a.cfg.rad(c), hw.clock()
                a.ferr = None
    return report


def _send_all(hw, cmd: str, arg, key: str, targets, dead: set, report: dict, timeline: list, skip_due: bool) -> dict:
    """``cmd`` to every axis of ``targets`` (``[(line, axes)]``): per line one non-blocking
    write of all its axes' commands, every line before any read. Returns per line what
    :meth:`_await_all` waits for. ``skip_due``: the answers still due from a cycle cut short
    are expected first (and skipped); otherwise unread input is dropped before the write."""
    waits = {}
    confirmed = hw.config.stream.answer_mode == AnswerMode.ANSW2
    for ln, axes in targets:
        if not axes:
            continue
        if ln.port in dead:
            for a in axes:
                report[a.cfg.joint][key] = "port lost"
            continue
        texts = [format_command(a.drive.node, cmd, arg) for a in axes]
        data = command_bytes(*texts)
        try:
            skip = ln.outstanding if skip_due else 0
            if not skip:
                ln.line.drain()
            n = ln.line.write_nowait(data, " ".join(texts))
        except PortLost as exc:
            dead.add(ln.port)
            for a in axes:
                report[a.cfg.joint][key] = f"port lost: {exc}"
            continue
        ln.outstanding = 0
        t = hw.clock()
        for a in axes:
            a.sent[cmd] = a.sent.get(cmd, 0) + 1
            timeline.append({"t": t, "event": f"{key} {'sent' if n == len(data) else 'queued'}", "joint": a.cfg.joint})
            if not confirmed:
                report[a.cfg.joint][key] = SENT_UNCONFIRMED
        waits[ln] = {"unsent": data[n:], "expect": deque([None] * skip + (list(axes) if confirmed else [])), "axes": axes}
    return waits


def _await_all(hw, waits: dict, deadline: float, key: str, dead: set, report: dict, timeline: list, confirm_s: float):
    """Finish what :meth:`_send_all` started, on every line at once, until ``deadline``:
    the rest of a write a full output buffer did not take, and the answers (in order)."""
    clock = hw.clock
    while True:
        active, rfds, wfds = False, [], []
        for ln, w in waits.items():
            if ln.port in dead or not (w["unsent"] or w["expect"]):
                continue
            try:
                if w["unsent"]:
                    n = ln.line.write_nowait(w["unsent"], key)
                    w["unsent"] = w["unsent"][n:]
                    if not w["unsent"]:
                        timeline.append({"t": clock(), "event": f"{key} sent", "joint": None})
                if w["expect"]:
                    for text in ln.line.poll_lines():
                        if text in ASYNC_ANSWERS:
                            continue
                        a = w["expect"].popleft()
                        if a is not None:
                            report[a.cfg.joint][key] = "ok" if text == OK else f"error: {text!r}"
                            timeline.append({"t": clock(), "event": f"{key} {'ok' if text == OK else 'error'}",
                                             "joint": a.cfg.joint})
                        if not w["expect"]:
                            break
            except PortLost as exc:
                dead.add(ln.port)
                for a in w["axes"]:
                    if report[a.cfg.joint][key] in (None, SENT_UNCONFIRMED):
                        report[a.cfg.joint][key] = f"port lost: {exc}"
                continue
            if w["unsent"] or w["expect"]:
                active = True
                fd = ln.line.fileno()
                if fd is not None:
                    (wfds if w["unsent"] else rfds).append(fd)
        left = deadline - clock()
        if not active or left <= 0:
            break
        wait = min(left, 0.002)
        try:
            if rfds or wfds:
                select.select(rfds, wfds, [], wait)
            else:
                time.sleep(min(wait, 0.0005))
        except (OSError, ValueError):  # a port closed under us: its read reports it
            time.sleep(0.0005)
    for ln, w in waits.items():
        if ln.port in dead:
            continue
        for a in w["axes"]:
            r = report[a.cfg.joint]
            if w["unsent"] and r[key] in (None, SENT_UNCONFIRMED):
                r[key] = f"not sent: {ln.port} does not take output (XOFF held?)"
            elif a in w["expect"]:
                r[key] = f"not confirmed: no answer within {confirm_s * 1e3:.0f} ms"
                timeline.append({"t": clock(), "event": f"{key} not confirmed", "joint": a.cfg.joint})


def _poll_rest(hw, moving: list, dead: set, report: dict, timeline: list):
    """One round of ``GN`` queries: one drive per line (the first in ``moving``), every line
    written before any is read. Axes found at rest (or on a lost port) leave ``moving``;
    the others go to its end, so every drive of a shared line gets its turn."""
    chosen: dict = {}
    for ln, a in moving:
        if ln.port not in dead and ln.port not in chosen:
            chosen[ln.port] = (ln, a)
    started = []
    for ln, a in chosen.values():
        try:
            started.append((ln, a, a.drive.start("GN")))
        except PortLost:
            dead.add(ln.port)
        except DriveError:
            pass
    for ln, a, pending in started:
        try:
            rpm = int(a.drive.finish(pending))
        except PortLost:
            dead.add(ln.port)
            continue
        except (DriveError, ValueError):
            continue
        if abs(rpm) <= max(2.0, 0.01 * a.cfg.sp_rpm):
            report[a.cfg.joint]["rest"] = True
            timeline.append({"t": hw.clock(), "event": "rest", "joint": a.cfg.joint})
            moving.remove((ln, a))
    polled = [(ln, a) for ln, a in chosen.values() if (ln, a) in moving]
    keep = [x for x in moving if x not in polled] + polled
    moving[:] = [x for x in keep if x[0].port not in dead]
