"""``riskspace replay RUN --ui``: the recording re-run, then shown in the browser with a timeline.

Two steps, kept apart so each is simple and checkable:

1. :func:`collect_frames` re-runs the recording headless, exactly as :func:`app.runtime.replay.replay`
   does (same engine from :func:`~app.runtime.replay.make_engine`, same inputs at the same ticks,
   same ``--set`` overrides), and keeps the engine's snapshot every ~33 ms of robot time — the
   same :class:`~app.runtime.contracts.Snapshot` records the live UI reads. ``tests/test_ui.py`` checks that its final state equals
   ``replay()``'s bit for bit.
2. :class:`ReplayViewer` serves those frames with the live UI's scene, status and plots, plus a
   timeline: play/pause, scrub, speed, step. Nothing is computed while watching.
"""

from __future__ import annotations

import bisect
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import viser

from app.runtime.recording import RecordingError, read_recording
from app.runtime.replay import apply_event, make_engine
from app.ui import guard, page
from app.ui.app import help_markdown, open_viser, setup_theme
from app.ui.plots import History, PlotsView
from app.ui.scene import SceneView
from app.ui.status import badge_html, status_html

SPEEDS = ("0.1×", "0.25×", "0.5×", "1×", "2×", "4×")


@dataclass
class ReplayFrames:
    frames: list  # app.runtime.contracts.Snapshot, ~30 Hz of robot time
    times: list[float]  # the timeline's time of each (monotonic across a recorded reset)
    report: dict
    meta: dict
    overrides: dict
    final_q: np.ndarray
    final_qd: np.ndarray
    truncated: bool
    states_compared: int = 0
    max_state_diff_rad: float = 0.0
    identical: bool = False
    source: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.times[-1] - self.times[0]) if self.times else 0.0


def collect_frames(path, overrides: dict | None = None, progress: bool = False) -> ReplayFrames:
    """Re-run the recording (as :func:`app.runtime.replay.replay`) and keep its ~30 Hz snapshots."""
    rec = read_recording(Path(path))
    overrides = dict(overrides or {})
    eng = make_engine(rec, overrides)
    end_tick = rec.report["tick"] if rec.report else None
    frames: list = []
    times: list[float] = []
    last = [None]
    compared, max_diff, identical = 0, 0.0, True
    bar = None
    if progress:
        from tqdm import tqdm

        ticks = [m["tick"] for _, m in rec.events]
        total = end_tick if end_tick is not None else (max(ticks) if ticks else 0)
        bar = tqdm(total=max(0, total - int(rec.meta.get("tick", 0))), unit="tick", unit_scale=True, desc="replay",
                   mininterval=0.5)

    def keep():
        s = eng.snapshot()
        if s is not last[0] and s is not None:
            last[0] = s
            if times and s.t_s < times[-1]:  # a recorded reset: time starts again; keep the timeline monotonic
                t = times[-1] + 1.0 / 30.0
            else:
                t = s.t_s
            if times and t == times[-1]:  # tick 0 twice: the engine's first snapshot (before any frame), kept,
                return  # then tick 0's result; the timeline stays strictly increasing
            frames.append(s)
            times.append(t)

    def run_to(tick: int):
        while eng.k < tick:
            eng.run_ticks(1)
            keep()
            if bar is not None:
                bar.update(1)

    keep()
    for topic, m in rec.events:
        run_to(m["tick"])
        if topic != "/state":
            apply_event(eng, topic, m, overrides)
        else:
            q_rec = np.asarray(m["q"], float)
            compared += 1
            max_diff = max(max_diff, float(np.max(np.abs(q_rec - eng.q))))
            identical = identical and bool(np.array_equal(q_rec, eng.q))
    if end_tick is not None:
        run_to(end_tick)
    if bar is not None:
        bar.close()
    return ReplayFrames(frames, times, eng.report(), rec.meta, overrides, eng.q.copy(), eng.qd.copy(), rec.truncated,
                        compared, max_diff, identical and compared > 0, str(path))


class ReplayViewer:
    """The frames in the browser: the live UI's scene/status/plots and a timeline."""

    def __init__(self, data: ReplayFrames, host: str = "127.0.0.1", port: int = 8080):
        from app.robot.model import RobotModel

        if not data.frames:
            raise RecordingError("the recording has no ticks to show")
        self.data = data
        guard.check_installed()  # the same Origin/Host check as the live UI (default rules)
        self.server = open_viser(host, port, "riskspace replay")  # a busy port is an error, not the next one
        self.port = self.server.get_port()
        page.register_title(self.port, "riskspace replay")
        self.url = f"http://{host}:{self.port}"
        self.robot = RobotModel()
        self._t0 = data.times[0]
        self._t = self._t0
        self._speed = 1.0
        self._playing = False
        self._shown = -1
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.history = History(maxlen=None)
        for f, t in zip(data.frames, data.times):  # rows for the plots, with the timeline's time
            self.history.append(f, t)
        server, gui = self.server, self.server.gui
        setup_theme(server, "riskspace replay")
        with server.atomic():
            self.scene = SceneView(server, self.robot)
            self.badge = gui.add_html(badge_html(None))
            self.clock = gui.add_html("")
            with gui.add_folder("Timeline"):
                self.play = gui.add_button("play", icon=viser.Icon.PLAYER_PLAY)
                self.slider = gui.add_slider("time [s]", min=0.0, max=max(data.duration_s, 1e-3), step=1.0 / 30.0, initial_value=0.0)
                self.speed = gui.add_dropdown("speed", SPEEDS, initial_value="1×")
                self.steps = gui.add_button_group("step", ("◀ 1 s", "◀ frame", "frame ▶", "1 s ▶"))
            tabs = gui.add_tab_group()
            with tabs.add_tab("Status", viser.Icon.GAUGE):
                self.status = gui.add_html(status_html(None))
            with tabs.add_tab("Run", viser.Icon.INFO_CIRCLE):
                gui.add_html(self._info_html())
                with gui.add_folder("View"):
                    for label, fn, on in (("arm meshes", self.scene.show_meshes, True), ("arm capsules", self.scene.show_capsules, True),
                                          ("buffer zones d̄_C", self.scene.show_buffer, False),
                                          ("target / tool paths", self.scene.show_trails, True)):
                        cb = gui.add_checkbox(label, on)
                        cb.on_update(lambda e, cb=cb, fn=fn: fn(cb.value))
            with tabs.add_tab("Help", viser.Icon.HELP):
                gui.add_markdown(help_markdown())
            plots = gui.add_panel()
            with plots.add_tab("Plots · 10 s to the cursor", viser.Icon.CHART_LINE):
                self.plots = PlotsView(gui)
            plots.dock_left()
            plots.set_width(380)

        @self.play.on_click
        def _(event):
            with self._lock:
                if not self._playing and self._t >= self.data.times[-1]:
                    self._t = self._t0  # at the end: play from the start
                self._playing = not self._playing
            self._play_label()

        @self.slider.on_update
        def _(event):
            if event.client_id is None:
                return
            with self._lock:
                self._t = self._t0 + float(self.slider.value)
                self._playing = False
            self._play_label()

        @self.speed.on_update
        def _(event):
            self._speed = float(self.speed.value.rstrip("×"))

        @self.steps.on_click
        def _(event):
            v = event.target.value
            with self._lock:
                self._playing = False
                i = self.index_at(self._t)
                if v == "◀ frame":
                    i = max(0, i - 1)
                    self._t = self.data.times[i]
                elif v == "frame ▶":
                    i = min(len(self.data.times) - 1, i + 1)
                    self._t = self.data.times[i]
                else:
                    self._t = min(max(self._t + (-1.0 if v.startswith("◀") else 1.0), self._t0), self.data.times[-1])
            self._play_label()

        self._thread = threading.Thread(target=self._run, name="ui-replay", daemon=True)
        self._thread.start()

    def _play_label(self):
        playing = self._playing
        self.play.label = "pause" if playing else "play"
        self.play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY

    def index_at(self, t: float) -> int:
        return max(0, bisect.bisect_right(self.data.times, t + 1e-9) - 1)

    def _info_html(self) -> str:
        import html as H

        d, rep = self.data, self.data.report or {}
        tir = rep.get("time_in_region_s") or {}
        regions = " · ".join(f"{k} {v:.1f} s" for k, v in tir.items())
        if d.overrides:
            verdict = f"what-if with {H.escape(str(d.overrides))} (the recorded run differs by up to {d.max_state_diff_rad:.3g} rad)"
        elif d.identical:
            verdict = f"identical bit for bit to the recorded run ({d.states_compared} samples)"
        else:
            verdict = f"DIFFERS from the recording by up to {d.max_state_diff_rad:.3g} rad"
        md = rep.get("min_distance_m")
        return ("<div style='font-size:.85em;padding:0 10px'>"
                f"<b>{H.escape(Path(d.source).name)}</b> · {d.duration_s:.1f} s · {len(d.frames)} frames"
                f"{' · <b>cut short</b>' if d.truncated else ''}<br>{verdict}<br>"
                f"closest distance {md if md is None else f'{md:.3f} m'} · collisions {rep.get('collisions', '—')} · "
                f"region switches {rep.get('region_switches', '—')}<br>{H.escape(regions)}</div>")

    def show(self, i: int):
        f = self.data.frames[i]
        t = self.data.times[i]
        with self.server.atomic():
            self.scene.update(f)
            self.badge.content = badge_html(f, paused_word="paused in the recording")
            self.status.content = status_html(f, show_drives=False, scene_tick=self.scene.tick)
            self.plots.update(self.history.window(t), t_now=t)
            self.clock.content = (f"<div style='font-size:.85em;color:#495057;padding:0 2px 4px'><b>{'playing' if self._playing else 'paused'}</b>"
                                  f" · t = {f.t_s:.2f} s (tick {f.tick}) · frame {i + 1}/{len(self.data.frames)}</div>")
            self.slider.value = round(t - self._t0, 6)
        self._shown = i

    def _run(self):
        period = 1.0 / 30.0
        last = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            with self._lock:
                if self._playing:
                    self._t += (now - last) * self._speed
                    if self._t >= self.data.times[-1]:
                        self._t = self.data.times[-1]
                        self._playing = False
                        ended = True
                    else:
                        ended = False
                else:
                    ended = False
                t = self._t
            last = now
            if ended:
                self._play_label()
            i = self.index_at(t)
            if i != self._shown:
                try:
                    self.show(i)
                except Exception as exc:  # noqa: BLE001 - keep the viewer alive
                    print(f"riskspace replay ui: {exc!r}", file=sys.stderr)
            self._stop.wait(period)

    def stop(self):
        self._stop.set()
        self._thread.join(2.0)
        self.server.stop()
        page.unregister_title(self.port)


def replay_ui(path: Path, overrides: dict | None = None, port: int = 8080, host: str = "127.0.0.1") -> int:
    """Re-run ``path`` headless, then serve it with a timeline until Ctrl-C. Returns the exit code."""
    try:
        data = collect_frames(path, overrides, progress=True)
    except (RecordingError, OSError) as exc:
        print(f"riskspace replay: {exc}", file=sys.stderr)
        return 2
    if not data.frames:
        print(f"riskspace replay: {path} has no ticks to show", file=sys.stderr)
        return 2
    viewer = ReplayViewer(data, host=host, port=port)
    print(f"replay of {path}: {len(data.frames)} frames, {data.duration_s:.1f} s -> UI {viewer.url}  (Ctrl-C to quit)")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, lambda *_: stop.set())
        except ValueError:  # not the main thread
            pass
    try:
        while not stop.wait(0.5):
            pass
    finally:
        viewer.stop()
    return 0
