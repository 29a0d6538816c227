"""Drives in the browser: a "stream to drives" toggle that asks first, and a STOP that does not.

* The toggle starts off. Switching it on never arms by itself: it opens a confirmation (a viser
  modal, on the browser that asked) naming the ports and, per joint, the measured position, the
  commanded one and their offset (before arming the streamer has read nothing yet: the table
  then shows what the controller commands now and says that arming reads the drives and starts
  the simulated arm at the measured pose). It refuses, and says why, when no drives are
  configured, they are busy or shut down, or ``arm()`` refuses (a drive not answering...).
  When the server is bound beyond loopback (a token exists) the token must be typed there.
  Cancel leaves everything off.
* STOP (always visible, above the tabs) calls ``drives.estop()`` at once in the click's thread —
  not behind any queue — and pauses the controller beside it.
* :class:`DriveMonitor` polls ``drives.status()`` at 2 Hz in its own thread, so a slow or hung
  serial port never stalls the scene; the toggle follows ``status["armed"]``.

The drive object (``app.drives.streamer.DriveStreamer``, or None) is used only through
``status()``, ``arm()``, ``disarm()`` and ``estop()``.
"""

from __future__ import annotations

import html
import math
import threading

from app.errors import RiskspaceError


class DriveMonitor:
    def __init__(self, drives, period_s: float = 0.5):
        self.drives = drives
        self.period_s = period_s
        self.status: dict | None = None
        self._stop = threading.Event()
        self._thread = None
        if drives is not None:
            self._thread = threading.Thread(target=self._run, name="ui-drives", daemon=True)
            self._thread.start()

    def refresh(self) -> dict | None:
        if self.drives is None:
            return None
        try:
            st = dict(self.drives.status() or {})
        except Exception as exc:  # noqa: BLE001 - a dead port is a state to show, not a crash
            st = {"configured": True, "armed": False, "_error": str(exc) or type(exc).__name__}
        self.status = st
        return st

    def _run(self):
        while not self._stop.is_set():
            self.refresh()
            self._stop.wait(self.period_s)

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)


def refusal(drives, st: dict | None) -> str | None:
    """Why arming is impossible right now, or None (``arm()`` itself checks the drives answer,
    and its refusal is shown too)."""
    if drives is None:
        return "no drives configured: start the server with riskspace serve --drives FILE.toml"
    if st is None:
        return "the drives have not reported a status yet"
    if st.get("_error"):
        return f"the drives do not answer: {st['_error']}"
    if st.get("configured") is False:
        return "no drives configured: start the server with --drives FILE.toml"
    state = str(st.get("state") or "")
    if state == "shut down":
        return "the drives are shut down (the server is exiting)"
    if state in ("arming", "stopping"):
        return f"the drives are {state}: wait for it to finish"
    for key in ("answering", "connected", "ok"):
        if st.get(key) is False:
            why = st.get("error") or st.get("message") or state or key
            return f"the drives do not answer: {why}"
    if isinstance(st.get("error"), str) and st["error"]:
        return f"the drives report an error: {st['error']}"
    return None


def _fmt(v, digits: int = 4) -> str:
    if isinstance(v, bool) or v is None:
        return "—" if v is None else str(v)
    if isinstance(v, (int, float)):
        return f"{v:.{digits}g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return html.escape(str(v))


def ports_text(st: dict) -> str:
    ports = st.get("ports")
    items = []
    if isinstance(ports, dict):
        items = [f"{k} ({v})" if v else str(k) for k, v in ports.items()]
    elif isinstance(ports, (list, tuple)):
        for p in ports:
            if isinstance(p, dict):
                extra = ", ".join(x for x in (f"{p['baud']} baud" if p.get("baud") else "",
                                               "/".join(map(str, p.get("joints") or ()))) if x)
                items.append(f"{p.get('port', '?')}" + (f" ({extra})" if extra else ""))
            else:
                items.append(str(p))
    elif ports:
        items = [str(ports)]
    if not items:
        joints = st.get("joints")
        if isinstance(joints, (list, tuple)):
            items = sorted({str(j.get("port")) for j in joints if isinstance(j, dict) and j.get("port")})
    return ", ".join(items) if items else "(the drives did not name their ports)"


def _pick(j: dict, word: str):
    """A joint's value for ``measured`` / ``commanded``: ``<word>_rad`` first, else any key with the
    word that is not counts, an age or a time."""
    if f"{word}_rad" in j:
        return j[f"{word}_rad"]
    for k, v in j.items():
        if word in k and not any(x in k for x in ("count", "age", "time", "sent")):
            return v
    return None


def joint_rows(st: dict, q_now=None, joint_names=()) -> list[dict]:
    """Per joint: measured and commanded position [rad] and their offset, as far as known.

    Before arming the streamer has not read the drives yet (``measured_rad`` is None) and sends
    nothing (``commanded_rad`` is None): the commanded column is then what the controller commands
    right now (``q_now``, the snapshot's q), so the table says where the arm would be sent."""
    joints = st.get("joints")
    if isinstance(joints, dict):
        joints = [{"joint": k, **(v if isinstance(v, dict) else {"measured_rad": v})} for k, v in joints.items()]
    rows = []
    names = list(joint_names or ())
    if isinstance(joints, (list, tuple)):
        for i, j in enumerate(joints):
            if not isinstance(j, dict):
                continue
            name = str(j.get("joint") or j.get("name") or i)
            meas, cmd = _pick(j, "measured"), _pick(j, "commanded")
            live = False
            if cmd is None and q_now is not None:
                idx = j.get("joint_index")
                if not isinstance(idx, int):
                    idx = names.index(name) if name in names else (i if i < len(q_now) else None)
                if idx is not None and 0 <= idx < len(q_now):
                    cmd, live = float(q_now[idx]), True
            off = None
            if isinstance(meas, (int, float)) and isinstance(cmd, (int, float)):
                off = float(meas) - float(cmd)
            elif isinstance(j.get("offset_rad"), (int, float)):
                off = float(j["offset_rad"])
            rows.append({"joint": name, "measured": meas, "commanded": cmd, "commanded_is_controller": live, "offset": off,
                         "following_error": j.get("following_error_rad")})
    return rows


def offsets_html(st: dict, q_now=None, joint_names=()) -> str:
    rows = joint_rows(st, q_now, joint_names)
    if not rows:
        return "<div style='color:#868e96'>the drives reported no joints</div>"
    out = ["<table style='font-size:.85em;width:100%;border-collapse:collapse'><tr style='color:#868e96'>"
           "<td>joint</td><td>measured [rad]</td><td>commanded [rad]</td><td>offset [deg]</td></tr>"]
    unread = any(r["measured"] is None for r in rows)
    for r in rows:
        off = r["offset"]
        big = off is not None and abs(math.degrees(off)) > 5.0
        off_s = "—" if off is None else f"{math.degrees(off):+.2f}"
        style = " style='color:#c92a2a'" if big else ""
        meas = "not read yet" if r["measured"] is None else _fmt(r["measured"])
        cmd = _fmt(r["commanded"]) + (" *" if r["commanded_is_controller"] else "")
        out.append(f"<tr><td>{html.escape(r['joint'])}</td><td>{meas}</td><td>{cmd}</td><td{style}><b>{off_s}</b></td></tr>")
    out.append("</table>")
    notes = []
    if any(r["commanded_is_controller"] for r in rows):
        notes.append("* what the controller commands now (nothing is sent before arming)")
    if unread:
        notes.append("positions not read yet: arming reads every drive, refuses one outside its limits and "
                     "starts the simulated arm at the measured pose, so streaming starts without a jump")
    if notes:
        out.append("<div style='font-size:.8em;color:#868e96'>" + "<br>".join(notes) + "</div>")
    return "".join(out)


def stop_text(st: dict) -> str | None:
    for key in ("last_stop", "last_stop_cause", "stop_cause"):
        v = st.get(key)
        if isinstance(v, dict):
            return " ".join(str(x) for x in (f"{v.get('kind', '')}:", v.get("message", ""), v.get("joint") or "",
                                             f"({v['time']})" if v.get("time") else "") if x)
        if v:
            return str(v)
    return None


def drives_armed(drives) -> bool:
    """``drives.armed`` (DriveStreamer's property), False without drives or when it cannot say."""
    if drives is None:
        return False
    try:
        return bool(getattr(drives, "armed", False))
    except Exception:  # noqa: BLE001 - a dead port: the interlocks have disarmed
        return False


CONFIRM_TIMEOUT_S = 30.0


class Confirmation:
    """An open "Stream to the drives?" dialog: it belongs to the browser that opened it."""

    def __init__(self, client_id, opened_s: float, elements: dict):
        self.client_id = client_id
        self.opened_s = opened_s
        self.elements = elements

    @property
    def modal(self):
        return self.elements["modal"]


class DrivePanel:
    """The toggle (in the Drives tab) and the STOP button (built by the caller, wired here).

    Each browser gets its own confirmation (built with its ``client.gui``, so only it sees it and
    only it can press its buttons); it is closed when that browser disconnects or after
    ``CONFIRM_TIMEOUT_S`` (``clock``, injectable), so nobody can hold arming hostage. Arming needs
    the browser to be unlocked (``gate.may_arm``) or the token typed in the dialog (pre-filled by
    ``offer_token(client)`` for a same-origin browser on this computer)."""

    def __init__(self, gui, drives, monitor: DriveMonitor, gate, engine, notify, joint_names=(), clock=None,
                 offer_token=None, confirm_timeout_s: float = CONFIRM_TIMEOUT_S):
        import time

        self.gui = gui
        self.joint_names = tuple(joint_names)
        self.drives = drives
        self.monitor = monitor
        self.gate = gate
        self.engine = engine
        self.notify = notify  # (client or None, title, body, color)
        self.clock = clock or time.monotonic
        self.offer_token = offer_token or (lambda client: "")
        self.confirm_timeout_s = float(confirm_timeout_s)
        self._lock = threading.Lock()
        self.confirmations: dict[int, Confirmation] = {}
        self.toggle = gui.add_checkbox("stream to drives", False,
                                       hint="send the controller's joint commands to the real drives (asks first)")
        self.info = gui.add_html(self._info_html(None))
        self.confirm: dict = {}  # the newest confirmation's elements (modal, token, arm, cancel), for tests
        self.toggle.on_update(self._on_toggle)

    @property
    def modal(self):
        c = self.confirm.get("modal")
        return c if c is not None and not c.closed else None

    # ------------------------------------------------------------------ STOP
    def stop(self, client=None):
        """Disarm at once (estop) and pause the controller (beside it, so a drive that takes its
        stopping time to come to rest does not delay the pause). Never raises."""
        msgs = []
        paused: list[str] = []

        def pause():
            try:
                self.engine.run_action("pause")
                paused.append("controller paused")
            except Exception as exc:  # noqa: BLE001
                paused.append(f"pause failed: {exc}")

        t = threading.Thread(target=pause, name="ui-stop-pause", daemon=True)
        t.start()
        if self.drives is not None:
            try:
                self.drives.estop()
                msgs.append("drives stopped (estop)")
            except Exception as exc:  # noqa: BLE001
                msgs.append(f"estop failed: {exc}")
        t.join(5.0)
        msgs += paused
        self._set_toggle(False)
        self.monitor.refresh()
        self.notify(client, "STOP", "; ".join(msgs), "red")

    # ------------------------------------------------------------------ toggle
    def _set_toggle(self, on: bool):
        self.toggle.value = bool(on)  # programmatic: the callback sees client_id None and ignores it

    def _on_toggle(self, event):
        if event.client_id is None:
            return
        if not self.toggle.value:  # switched off by the user: disarm
            self._disarm(event.client)
            return
        self._set_toggle(False)  # never on before the confirmation
        st = self.monitor.refresh()
        why = refusal(self.drives, st)
        if why is not None:
            self.info.content = self._info_html(why)
            self.notify(event.client, "Cannot stream to the drives", why, "red")
            return
        with self._lock:
            if event.client_id in self.confirmations:
                return  # this browser's dialog is open already
            self.confirmations[event.client_id] = None  # reserved
        try:
            self._open_confirmation(event.client, st)
        except Exception:
            with self._lock:
                self.confirmations.pop(event.client_id, None)
            raise

    def _disarm(self, client):
        if self.drives is None:
            return
        try:
            self.drives.disarm()
            self.notify(client, "Drives", "disarmed: no longer streaming", "blue")
        except Exception as exc:  # noqa: BLE001
            self.notify(client, "Disarm failed", str(exc), "red")
        self.monitor.refresh()

    def close_confirmation(self, client_id, why: str | None = None):
        """Close (and forget) that browser's dialog, if it has one."""
        with self._lock:
            conf = self.confirmations.pop(client_id, None)
        if conf is None:
            return
        try:
            if not conf.modal.closed:
                conf.modal.close()
        except Exception:  # noqa: BLE001 - the browser has gone
            pass
        client = conf.elements.get("client")
        if why and client is not None:  # only that browser (None would tell every browser)
            self.notify(client, "Drives", why, "blue")

    def forget(self, client_id):
        """The browser disconnected: its dialog goes with it."""
        self.close_confirmation(client_id)

    def expire(self):
        """Close every dialog older than the time-out (called by the UI's poll)."""
        now = self.clock()
        with self._lock:
            old = [cid for cid, c in self.confirmations.items()
                   if c is not None and now - c.opened_s > self.confirm_timeout_s]
        for cid in old:
            self.close_confirmation(cid, f"the arm confirmation expired after {self.confirm_timeout_s:g} s: nothing armed")

    def _open_confirmation(self, client, st: dict):
        gui = client.gui
        cid = client.client_id
        modal = gui.add_modal("Stream to the drives?")
        need_token = not self.gate.may_arm(cid)
        with modal:
            gui.add_html(
                "<div style='font-size:.9em'>The arm will follow the controller. Check the offsets between where "
                "each joint <b>is</b> (measured) and where the controller would <b>send</b> it (commanded): "
                "a large offset means a jump when streaming starts.</div>"
                f"<div style='margin:8px 0 4px 0'><b>Ports:</b> {html.escape(ports_text(st))}</div>"
                + offsets_html(st, self._q_now(), self.joint_names))
            token_in = None
            if need_token:
                offered = self.offer_token(client)
                token_in = gui.add_text("token", offered,
                                        hint="arming needs the token printed at start (RISKSPACE_TOKEN)"
                                             + ("; offered here because this browser is on this computer" if offered else ""))
            err = gui.add_html("")
            go = gui.add_button("Arm and stream", color="red")
            cancel = gui.add_button("Cancel")
        elements = {"modal": modal, "token": token_in, "arm": go, "cancel": cancel, "error": err, "client": client}
        conf = Confirmation(cid, self.clock(), elements)
        with self._lock:
            self.confirmations[cid] = conf
        self.confirm = elements

        def mine() -> bool:
            with self._lock:
                return self.confirmations.get(cid) is conf

        @cancel.on_click
        def _(event):
            self.close_confirmation(cid)
            self._set_toggle(drives_armed(self.drives))

        @go.on_click
        def _(event):
            if event.client_id != cid or not mine():
                return
            if self.clock() - conf.opened_s > self.confirm_timeout_s:
                self.close_confirmation(cid, "the arm confirmation expired: nothing armed, open it again")
                return
            if not self.gate.may_arm(cid):
                if token_in is None or not self.gate.unlock(cid, token_in.value):
                    err.content = "<div style='color:#c92a2a;font-weight:600'>wrong token: the drives stay off</div>"
                    return
            why = refusal(self.drives, self.monitor.refresh())
            if why is not None:
                err.content = f"<div style='color:#c92a2a;font-weight:600'>{html.escape(why)}</div>"
                return
            err.content = "<div style='color:#868e96'>arming: checking every drive…</div>"
            try:
                self.drives.arm()
            except (RiskspaceError, Exception) as exc:  # noqa: BLE001 - refusal with a message
                err.content = f"<div style='color:#c92a2a;font-weight:600'>refused: {html.escape(str(exc))}</div>"
                return
            self.close_confirmation(cid)
            st2 = self.monitor.refresh() or {}
            self._set_toggle(bool(st2.get("armed", True)))
            self.notify(event.client, "Drives armed", "streaming the controller's commands; STOP disarms at once", "red")

    # ------------------------------------------------------------------ poll (UI thread, ~2 Hz)
    def poll(self):
        self.expire()
        st = self.monitor.status
        self._set_toggle(bool(st and st.get("armed")))
        self.info.content = self._info_html(None)

    def _q_now(self):
        try:
            snap = self.engine.snapshot()
            return None if snap is None else snap.q_rad
        except Exception:  # noqa: BLE001
            return None

    def _info_html(self, why: str | None) -> str:
        st = self.monitor.status
        parts = []
        if self.drives is None:
            parts.append("<b>No drives configured.</b> Start the server with <code>riskspace serve --drives FILE.toml</code> "
                         "to stream to the FAULHABER drives; until then the arm is simulated only.")
        elif st is None:
            parts.append("waiting for the drives' status…")
        else:
            if st.get("_error"):
                parts.append(f"<b style='color:#c92a2a'>not answering:</b> {html.escape(st['_error'])}")
            armed = bool(st.get("armed"))
            parts.append(f"<b>{'ARMED — streaming' if armed else 'disarmed'}</b> · ports: {html.escape(ports_text(st))}")
            cause = stop_text(st)
            if cause:
                parts.append(f"last stop: {html.escape(cause)}")
            err = st.get("last_error")
            if isinstance(err, dict) and err.get("message"):
                parts.append(f"<span style='color:#c92a2a'>last error: {html.escape(str(err['message']))}</span>")
            parts.append(offsets_html(st, self._q_now(), self.joint_names))
        if why:
            parts.append(f"<div style='color:#c92a2a;font-weight:600'>{html.escape(why)}</div>")
        parts.append("<div style='color:#868e96'>arming asks for the token printed at start (offered in the dialog to a "
                     "browser on this computer).</div>")
        return "<div style='font-size:.85em;padding:0 10px'>" + "<br>".join(parts) + "</div>"


__all__ = ["DriveMonitor", "DrivePanel", "drives_armed", "refusal", "offsets_html", "joint_rows", "ports_text"]

