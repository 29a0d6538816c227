"""The browser view of ``riskspace serve`` (viser): http://127.0.0.1:8080.

Threads (none of them is the control loop, and none holds anything the loop waits for):

* viser's server thread (websocket, asyncio) and its callback pool: GUI callbacks only queue
  work on the command worker (or, for STOP, call ``drives.estop()`` directly);
* ``ui-frames`` (this module): looks for a new ``engine.snapshot()`` (an immutable
  :class:`~app.runtime.contracts.Snapshot` the loop swaps in) every few ms and draws it at once,
  inside one ``server.atomic()``: the scene, the badge, the run line and the Status panel, all
  from that one snapshot; every 0.1 s the plots and the parameter controls (``engine.params``);
* ``ui-commands`` (:class:`~app.ui.tuning.CommandWorker`): applies parameter changes through
  ``engine.set_params`` and runs start/pause/reset/step, scenario and recording commands;
* ``ui-drives`` (:class:`~app.ui.drives.DriveMonitor`): ``drives.status()`` at 2 Hz.

Who may do what is decided on the server (:mod:`app.ui.guard`): a foreign ``Origin`` or ``Host``
never gets past the handshake; a browser that may not change anything has its messages dropped
before viser stores or broadcasts them (and sees its controls disabled); arming needs the token
(:class:`Gate`); while the drives are armed, reset, step, scenario, task and controller wait.

The scene's kinematics use the UI's own :class:`~app.robot.model.RobotModel` (pinocchio's data
is not thread-safe and the loop owns the engine's).
"""

from __future__ import annotations

import html
import sys
import threading
import time
import traceback
from pathlib import Path

import viser

from app.api.security import OriginPolicy, is_loopback
from app.data import STATIC_DIR  # the top-level static/ (installed as app/static)
from app.robot.model import RobotModel
from app.runtime import params as P
from app.ui import guard, page
from app.ui.drives import DriveMonitor, DrivePanel, drives_armed
from app.ui.gate import Gate
from app.ui.plots import History, PlotsView
from app.ui.scene import SceneView
from app.ui.status import badge_html, run_line_html, starting_html, status_html
from app.ui.tuning import CommandWorker, Job, TuningPanel

MAX_DRAW_HZ = 60.0  # at most this many scene updates a second (the loop publishes ~30 snapshots a second)
POLL_S = 0.008  # how often the frame thread looks for a new snapshot
SLOW_S = 0.1  # plots, control values, run tab
DRIVES_S = 0.5
STARTING_WORDS = "compiling the control kernels (first run only, about 20 s); this page fills in by itself"
MIN_GAP_S = 0.005  # at least this long outside server.atomic() between two frames


def help_markdown() -> str:
    """The Help tab: the regions, the view, and every slider with its default (and the paper's)."""
    text = (STATIC_DIR / "help.md").read_text(encoding="utf-8")
    rows = ["", "#### The parameters (defaults: serve's; each help says where the paper differs)", "",
            "| parameter | default | what it does |", "|---|---|---|"]
    for name, s in P.SPECS.items():
        if s.kind == "float":
            d = f"{s.default:g} {s.unit}".strip()
        else:
            d = str(s.default)
        rows.append(f"| `{name}` | {d} | {s.help} |")
    rows += ["", "Sliders marked *log₁₀* move the logarithm of the value; the box below each shows "
                 "(and accepts) the exact value. `k_r, b_r` are also shown as natural frequency "
                 "ω_n = √k_r and damping ratio ζ = b_r / (2√k_r). Every change goes through the same "
                 "validation as the HTTP API; a refused value is named in red and the control goes back."]
    return text + "\n".join(rows)


def open_viser(host: str, port: int, label: str) -> viser.ViserServer:
    """viser on exactly ``host:port`` (0: a free one): viser would move a busy port silently to
    the next, so a taken port is a :class:`~app.ports.PortInUse` naming it (:mod:`app.ports`)."""
    from app.ports import check_free, claimed

    check_free(host, port, "UI", "--ui-port")
    server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
    try:
        claimed(port, server.get_port(), "UI", host, "--ui-port")  # taken between the check and the bind
    except Exception:
        server.stop()
        raise
    return server


def setup_theme(server: viser.ViserServer, title: str = "riskspace"):
    gui = server.gui
    gui.configure_theme(control_width="large", show_share_button=False, show_logo=False, brand_color=(28, 126, 214))
    gui.set_panel_label(title)
    gui.main_panel.dock_right()
    gui.main_panel.set_width(410)


class UiServer:
    """The live UI around one engine (an in-process Engine or an EngineProcess)."""

    def __init__(self, engine, host: str = "127.0.0.1", port: int = 8080, token: str | None = None, drives=None,
                 api_url: str | None = None, recordings_dir: Path | str | None = None, lock_changes: bool | None = None,
                 allow_origins=(), allow_hosts=(), clock=time.monotonic):
        """``token``: arming always needs it (one is generated when None); ``lock_changes``: every
        change needs it too (default: when bound beyond loopback); ``allow_origins`` /
        ``allow_hosts``: beyond the server's own (see :mod:`app.api.security`); ``clock``: for the
        arm confirmation's time-out."""
        self._open(host, port, token, lock_changes, allow_origins, allow_hosts, clock)
        self.attach(engine, drives=drives, api_url=api_url, recordings_dir=recordings_dir)

    @classmethod
    def starting(cls, host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
                 lock_changes: bool | None = None, allow_origins=(), allow_hosts=(), clock=time.monotonic,
                 what: str = STARTING_WORDS) -> UiServer:
        """The page up before the engine is: it says "starting…" (``what``, and the seconds since)
        while the control kernels compile on a first run; :meth:`attach` then fills it in, on the
        same port and websocket (the open page needs no reload)."""
        self = cls.__new__(cls)
        self._open(host, port, token, lock_changes, allow_origins, allow_hosts, clock)
        self._starting_what = what
        self._starting_t0 = time.monotonic()
        self.badge.content = starting_html(what, 0.0)
        self._starting_thread = threading.Thread(target=self._tick_starting, name="ui-starting", daemon=True)
        self._starting_thread.start()
        return self

    def _tick_starting(self):
        while not self._stop.wait(1.0) and not self._attached:
            self.badge.content = starting_html(self._starting_what, time.monotonic() - self._starting_t0)

    def _open(self, host, port, token, lock_changes, allow_origins, allow_hosts, clock):
        import secrets

        self.token = token or secrets.token_urlsafe(18)
        self._clock = clock
        policy = OriginPolicy(host, allow_origins, allow_hosts)  # raises on a malformed --allow-host
        guard.check_installed()  # Origin/Host in front of viser's websocket, or no UI at all
        if lock_changes is None:
            lock_changes = not is_loopback(host)
        self.gate = Gate(self.token, lock_changes)
        self._refused_at: dict[int, float] = {}
        self._open_to_all: set[str] = set()  # shared widgets every browser may use (STOP)
        self._read_only_sends: dict[int, tuple[object, int]] = {}  # locked browsers: (client, sends left)
        self._read_only_lock = threading.Lock()
        self._attached = False
        self._stop = threading.Event()
        self.server = open_viser(host, port, "riskspace")  # a busy port is an error, not the next one
        self.port = self.server.get_port()  # the one bound (port 0: the OS's choice)
        guard.register_policy(self.port, policy)
        page.register_title(self.port, "riskspace")
        # before any widget exists: a browser that connects while the page is being built is gated too
        guard.install_message_filter(self.server, self.gate.may_change, allowed_uuids=lambda: self._open_to_all,
                                     on_refused=self._refused)
        try:
            guard.self_test(host, self.port)
        except Exception:
            self.server.stop()
            raise
        self.host = host
        self.url = f"http://{'[' + host + ']' if ':' in host else host}:{self.port}"
        setup_theme(self.server)
        self.badge = self.server.gui.add_html(badge_html(None))  # first: it says "starting" until attach()

    def attach(self, engine, drives=None, api_url: str | None = None, recordings_dir: Path | str | None = None):
        """Build the page around ``engine`` (an in-process Engine or an EngineProcess) and start drawing."""
        if self._attached:
            raise RuntimeError("the UI is attached to an engine already")
        self._attached = True
        self.engine = engine
        self.drives = drives
        self.api_url = api_url
        self.recordings_dir = Path(recordings_dir) if recordings_dir is not None else None
        self.robot = RobotModel()
        self.history = History()
        self._last_snap = None
        self.frame_lock = threading.Lock()  # held while a frame is drawn (readers of the view: tests)
        self._rate = _RateMeter()
        self.errors: list[str] = []  # frame errors (kept, not raised: the UI must not die)
        self.worker = CommandWorker(self._on_result)
        self.monitor = DriveMonitor(drives)
        server = self.server
        gui = server.gui
        with server.atomic():
            self.badge.content = badge_html(engine.snapshot())
            self.scene = SceneView(server, self.robot)
            # --- always visible: state badge (above), STOP, run line
            self.stop_button = gui.add_button("STOP", color="red", icon=viser.Icon.HAND_STOP,
                                              hint="disarm the drives at once (estop) and pause the controller")
            self.runline = gui.add_html("")
            tabs = gui.add_tab_group()
            with tabs.add_tab("Status", viser.Icon.GAUGE):
                self.status = gui.add_html(status_html(None))
            with tabs.add_tab("Tune", viser.Icon.ADJUSTMENTS):
                self.message = gui.add_html(_msg_html(None, "changes go through the same validation as the HTTP API"))
                self.tuning = TuningPanel(gui, engine, self.worker, self.message, gate=self.gate, refuse=self._locked,
                                          armed=self._armed)
            with tabs.add_tab("Run", viser.Icon.PLAYER_PLAY):
                self._build_run(gui)
            with tabs.add_tab("Drives", viser.Icon.ENGINE):
                self.drive_panel = DrivePanel(gui, drives, self.monitor, self.gate, engine, self._notify, self.robot.joint_names,
                                              clock=self._clock, offer_token=self._offer_token)
            with tabs.add_tab("Help", viser.Icon.HELP):
                gui.add_markdown(help_markdown())
            self.tabs = tabs
            plots = gui.add_panel()
            with plots.add_tab("Plots · last 10 s", viser.Icon.CHART_LINE):
                self.plots = PlotsView(gui)
            plots.dock_left()
            plots.set_width(380)
            self.plots_panel = plots
        self.stop_button.on_click(lambda event: self.drive_panel.stop(event.client))
        self._open_to_all.add(self.stop_button._impl.uuid)
        if self.gate.active:
            server.on_client_connect(self._add_unlock)
            for client in server.get_clients().values():  # browsers that came while the page said "starting"
                self._add_unlock(client)
        server.on_client_disconnect(self._forget)
        self._thread = threading.Thread(target=self._run, name="ui-frames", daemon=True)
        self._thread.start()
        return self

    # ------------------------------------------------------------------ Run tab
    def _build_run(self, gui):
        from app.sim.scenarios import list_scenarios

        scen = [s["name"] for s in list_scenarios()]
        cur = getattr(self.engine, "scenario_name", None) or _field(self.engine.snapshot(), "scenario")
        options = tuple(scen) if cur in scen or cur is None else (cur, *scen)
        if cur is None:
            options = ("(live source)", *scen)
        self.scenario = gui.add_dropdown("scenario", options, initial_value=cur if cur in options else options[0],
                                         hint="the simulated person (resets the run)")
        self.run_buttons = gui.add_button_group("run", ("start", "pause", "reset", "step"),
                                                hint="step: 0.1 s of control ticks, then pause")
        self.record_name = gui.add_text("recording name", "", hint="blank: run-YYYYmmdd-HHMMSS; saved in the recordings folder")
        self.record_button = gui.add_button("start recording", icon=viser.Icon.PLAYER_RECORD)
        with gui.add_folder("View"):
            self.v_meshes = gui.add_checkbox("arm meshes", True)
            self.v_caps = gui.add_checkbox("arm capsules", True)
            self.v_buffer = gui.add_checkbox("buffer zones d̄_C", False, hint="the robot's capsules grown by d̄_C: a person's capsule "
                                             "touching this shell is an active pair")
            self.v_trails = gui.add_checkbox("target / tool paths", True)
        self.v_meshes.on_update(lambda e: self.scene.show_meshes(self.v_meshes.value))
        self.v_caps.on_update(lambda e: self.scene.show_capsules(self.v_caps.value))
        self.v_buffer.on_update(lambda e: self.scene.show_buffer(self.v_buffer.value))
        self.v_trails.on_update(lambda e: self.scene.show_trails(self.v_trails.value))

        @self.scenario.on_update
        def _(event):
            if event.client_id is None or self.scenario.value not in scen:
                return
            refused = not self.gate.allowed(event)
            if refused:
                self._locked(event.client)
            if refused or self._refuse_armed(event.client, f"scenario {self.scenario.value}"):
                cur = _field(self.engine.snapshot(), "scenario")
                if cur in self.scenario.options:
                    self.scenario.value = cur
                return
            name = self.scenario.value
            self.worker.submit(Job(f"scenario {name}", lambda: self.engine.load_scenario(name) and None, client=event.client))

        @self.run_buttons.on_click
        def _(event):
            if not self.gate.allowed(event):
                return self._locked(event.client)
            action = event.target.value
            if action in ("reset", "step") and self._refuse_armed(event.client, action):
                return
            steps = None
            if action == "step":
                rate = (_field(self.engine.snapshot(), "loop") or {}).get("rate_hz") or 1000.0
                steps = max(1, int(round(float(rate) * 0.1)))
            self.worker.submit(Job(action, lambda: self.engine.run_action(action, steps) and None, client=event.client))

        @self.record_button.on_click
        def _(event):
            if not self.gate.allowed(event):
                return self._locked(event.client)
            rec = _field(self.engine.snapshot(), "recording") or {}
            if rec.get("active"):
                self.worker.submit(Job("stop recording", self._stop_recording, client=event.client))
            else:
                name = self.record_name.value.strip() or time.strftime("run-%Y%m%d-%H%M%S")
                self.worker.submit(Job(f"record {name}", lambda: self._start_recording(name), client=event.client))

    def _start_recording(self, name: str) -> str:
        if name.endswith(".mcap"):
            name = name[:-5]
        if self.recordings_dir is None and self.api_url:  # the API owns the recordings folder (serve --recordings)
            import httpx

            headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
            r = httpx.post(f"{self.api_url}/api/recordings", json={"action": "start", "name": name}, headers=headers, timeout=10.0)
            if r.status_code >= 400:
                from app.errors import RiskspaceError

                raise RiskspaceError(r.json().get("error", r.text))
            return f"recording to {r.json().get('path', name)}"
        import re

        from app.errors import ParamError

        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", name) or ".." in name:
            raise ParamError("name", "letters, digits, '_', '.', '-' only (at most 64), no path")
        folder = self.recordings_dir or Path("recordings")
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{name}.mcap"
        if path.exists():
            from app.errors import RiskspaceError

            raise RiskspaceError(f"{path.name} exists already")
        st = self.engine.start_recording(path)
        return f"recording to {st.get('path', path)}"

    def _stop_recording(self) -> str:
        st = self.engine.stop_recording()
        return f"saved {st.get('path', '')} ({st.get('messages', 0)} messages)"

    # ------------------------------------------------------------------ the token gate
    def _add_unlock(self, client):
        """Per browser (only it sees these): the token box that unlocks its changes."""
        gui = client.gui
        folder = gui.add_folder("Locked — type the token to change anything", order=self.runline.order + 0.5)
        with folder:
            box = gui.add_text("token", "", hint="this server is bound beyond loopback: the token it printed at start "
                                                "(RISKSPACE_TOKEN); STOP works without it")
            go = gui.add_button("unlock", icon=viser.Icon.LOCK_OPEN)
        self.unlock_elements = {"folder": folder, "token": box, "button": go}  # the newest browser's (tests)
        # its controls shown disabled: sent now and again over the next second (this per-browser
        # message may reach the page before the shared widgets do; those it would miss)
        guard.show_read_only(self.server, client, True, self._open_to_all)
        self._read_only_sends[client.client_id] = (client, 10)

        @go.on_click
        def _(event):
            if self.gate.unlock(client.client_id, box.value):
                with self._read_only_lock:
                    self._read_only_sends.pop(client.client_id, None)
                    guard.show_read_only(self.server, client, False, self._open_to_all)
                folder.remove()
                self._notify(client, "Unlocked", "changes from this browser are applied", "green")
            else:
                self._notify(client, "Wrong token", "this browser stays read-only", "red")

    def _locked(self, client):
        self._notify(client, "Locked", "this server is bound beyond loopback: type the token in the Unlock box first", "red")

    def _refused(self, client_id, message):
        """A dropped message (app.ui.guard): say so to that browser, at most every 2 s."""
        now = time.monotonic()
        if now - self._refused_at.get(client_id, -1e9) < 2.0:
            return
        self._refused_at[client_id] = now
        client = self.server.get_clients().get(client_id)
        if client is not None:
            self._locked(client)

    def _forget(self, client):
        self.gate.forget(client.client_id)
        self._refused_at.pop(client.client_id, None)
        self._read_only_sends.pop(client.client_id, None)
        self.drive_panel.forget(client.client_id)

    def _offer_token(self, client) -> str:
        """The token, pre-filled in the arm confirmation, for a same-origin browser on this
        computer only (loopback address, loopback Origin); empty for everyone else."""
        info = guard.peer(self.server, client.client_id)
        if not info or not info.get("address") or not is_loopback(info["address"]):
            return ""
        origin = info.get("origin")
        if origin is None or not origin.lower().startswith("http://"):
            return ""
        from app.api.security import split_host

        parsed = split_host(origin[len("http://"):])
        if parsed is None or parsed[1] != self.port or not is_loopback(parsed[0].strip("[]")):
            return ""
        return self.token

    def _armed(self) -> bool:
        return drives_armed(self.drives)

    def _refuse_armed(self, client, what: str) -> bool:
        """True (and the browser is told) when the drives are armed: ``what`` would move the real
        arm hard, so it waits until they are disarmed."""
        if not self._armed():
            return False
        why = f"{what}: the drives are armed — disarm first"
        self.message.content = _msg_html(False, why)
        self._notify(client, "Refused", why, "red")
        return True

    # ------------------------------------------------------------------ feedback
    def _notify(self, client, title: str, body: str, color: str | None = None):
        clients = [client] if client is not None else list(self.server.get_clients().values())
        for c in clients:
            try:
                c.add_notification(title, body, auto_close_seconds=6.0, color=color)
            except Exception:  # noqa: BLE001 - the browser may have gone
                pass

    def _on_result(self, job: Job, ok: bool, msg: str):
        self.tuning.on_result(job, ok, msg)
        if ok:
            self.message.content = _msg_html(True, f"{job.label}{': ' + msg if msg else ''}")
        else:
            self.message.content = _msg_html(False, f"{job.label} refused — {msg}")
            self._notify(job.client, "Refused", msg, "red")
        if msg and ok and job.client is not None and job.label.startswith(("record", "stop recording")):
            self._notify(job.client, "Recording", msg, "blue")

    # ------------------------------------------------------------------ frames
    def _run(self):
        """Look for a new snapshot every :data:`POLL_S` and draw it at once (the view trails the
        loop by the snapshot period plus this, not by a frame clock of its own); the plots, the
        controls' values and the run tab every :data:`SLOW_S`, the drives every :data:`DRIVES_S`."""
        last_slow = last_drives = -1e9
        while not self._stop.is_set():
            now = time.monotonic()
            slow, drives = now - last_slow >= SLOW_S, now - last_drives >= DRIVES_S
            try:
                drew = self._frame(slow, drives)
            except Exception:  # noqa: BLE001 - keep drawing; remember what went wrong
                drew = False
                err = traceback.format_exc()
                if len(self.errors) < 20:
                    self.errors.append(err)
                    print(f"riskspace ui: frame error\n{err}", file=sys.stderr)
            last_slow = now if slow else last_slow
            last_drives = now if drives else last_drives
            # never straight back into server.atomic(): viser sends the broadcast only while no
            # atomic block is open, and a loop that is behind would otherwise starve every page
            wait = max(1.0 / MAX_DRAW_HZ - (time.monotonic() - now), MIN_GAP_S) if drew else POLL_S
            self._stop.wait(wait)

    def _frame(self, slow: bool, drives: bool) -> bool:
        """One pass: draw a new snapshot if there is one (True), and the slow parts when due."""
        snap = self.engine.snapshot()
        new = snap is not None and snap is not self._last_snap
        if not new and not slow and not drives:
            return False
        with self.frame_lock, self.server.atomic():
            if new:
                self._draw(snap)
            if slow and self._last_snap is not None:
                self.plots.update(self.history.window())
                self.tuning.poll(dict(self.engine.params))
                self._sync_run(self._last_snap)
                with self._read_only_lock:
                    for cid, (client, left) in list(self._read_only_sends.items()):
                        if self.gate.may_change(cid) or left <= 0:
                            self._read_only_sends.pop(cid, None)
                            continue
                        guard.show_read_only(self.server, client, True, self._open_to_all)
                        self._read_only_sends[cid] = (client, left - 1)
            if drives:
                self.drive_panel.poll()
        return new

    def _draw(self, snap):
        """One snapshot, one view: the scene (meshes, capsules, people, risk lines, label), the
        badge, the run line and the Status panel (its pair table, ``scene tick N``) all from
        ``snap``, inside the caller's ``server.atomic()``. A reset or a new scenario (the tick
        goes back) clears the plots' history and the tool trail."""
        prev = self._last_snap
        if prev is not None and snap.tick < prev.tick:
            self.history.clear()
            self.scene.clear_trails()
            self.plots.update(self.history.window())
        if not self.scene.update(snap):
            return
        self._last_snap = snap
        self.history.append(snap)
        self._rate.add(snap.tick, snap.t_s)
        armed = self.drives is not None and bool((self.monitor.status or {}).get("armed"))
        self.badge.content = badge_html(snap)
        self.runline.content = run_line_html(snap, armed)
        self.status.content = status_html(snap, self._rate.rate_hz(), self.monitor.status, self.drives is not None,
                                          scene_tick=self.scene.tick)

    def _sync_run(self, snap):
        rec = snap.recording
        label = "stop recording" if rec.get("active") else "start recording"
        if self.record_button.label != label:
            self.record_button.label = label
        cur = snap.scenario
        if cur and cur in self.scenario.options and self.scenario.value != cur:
            self.scenario.value = cur

    @staticmethod
    def element_id(handle) -> str:
        """The DOM id of a GUI element (viser gives each input its uuid as id)."""
        return handle._impl.uuid

    # ------------------------------------------------------------------ life cycle
    def stop(self):
        self._stop.set()
        if self._attached:
            if self._thread.is_alive():
                self._thread.join(2.0)
            self.worker.stop()
            self.monitor.stop()
        self.server.stop()
        guard.unregister_policy(self.port)
        page.unregister_title(self.port)


class _RateMeter:
    """Ticks per wall-clock second over the last ~2 s of snapshots."""

    def __init__(self):
        self._pts: list[tuple[float, int]] = []

    def add(self, tick, t_s):
        if tick is None:
            return
        now = time.monotonic()
        if self._pts and tick < self._pts[-1][1]:
            self._pts.clear()
        self._pts.append((now, int(tick)))
        while self._pts and now - self._pts[0][0] > 2.0:
            self._pts.pop(0)

    def rate_hz(self):
        if len(self._pts) < 2:
            return None
        (t0, k0), (t1, k1) = self._pts[0], self._pts[-1]
        return (k1 - k0) / (t1 - t0) if t1 > t0 else None


def _msg_html(ok, text: str) -> str:
    if ok is None:
        return f"<div style='font-size:.8em;color:#868e96;padding:0 10px 4px'>{html.escape(text)}</div>"
    colour, mark = ("#2b8a3e", "✓") if ok else ("#c92a2a", "✗")
    return f"<div style='font-size:.85em;color:{colour};padding:0 10px 4px;font-weight:600'>{mark} {html.escape(text)}</div>"


def _field(snap, name: str):
    """A field of a snapshot that may not exist yet (None before the first)."""
    return None if snap is None else getattr(snap, name)
