"""The browser UI (app/ui): pure helpers, the replay collector, and the real page in headless
Chromium (Debian's /usr/bin/chromium driven by Playwright; no browser download).

The browser tests share one real engine (500 Hz, real time, simulated person exp2), one UI with a
fake drive object and a token, and one page. They are skipped, with the reason, when Chromium or
Playwright is missing.
"""

from __future__ import annotations

import io
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from app.runtime.contracts import ActivePair, Snapshot
from app.ui.plots import History
from app.ui.scene import (
    capsule_instances,
    pair_risks,
    quat_z_to,
    risk_rgb,
    srgb_to_linear,
)
from app.ui.status import badge_html, status_html

pytestmark = pytest.mark.realtime  # real sockets, threads, ptys or a browser: run apart (.ci/run)

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
TOKEN = "s3cret-token"


# ---------------------------------------------------------------------------- no browser
def _rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_capsule_instances_reproduce_the_capsules():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20, 3))
    b = a + rng.normal(size=(20, 3))
    b[0] = a[0]  # a sphere
    b[1] = a[1] - np.array([0, 0, 0.3])  # pointing straight down
    r = rng.uniform(0.02, 0.2, 20)
    (cp, cq, cs), (hp, hq, hs) = capsule_instances(a, b, r)
    for i in range(20):
        R = _rot(cq[i])
        # the unit cylinder's end centres (0, 0, +-0.5) land on b and a
        assert np.allclose(cp[i] + R @ (cs[i] * [0, 0, 0.5]), b[i], atol=1e-9)
        assert np.allclose(cp[i] + R @ (cs[i] * [0, 0, -0.5]), a[i], atol=1e-9)
        assert np.allclose(cs[i, :2], r[i])
        # the caps point outwards: +z of the b cap along b - a, of the a cap along a - b
        if i != 0:
            u = (b[i] - a[i]) / np.linalg.norm(b[i] - a[i])
            assert np.allclose(_rot(hq[i]) @ [0, 0, 1], u, atol=1e-9)
            assert np.allclose(_rot(hq[20 + i]) @ [0, 0, 1], -u, atol=1e-9)
    assert np.allclose(hp[:20], b) and np.allclose(hp[20:], a) and np.allclose(hs[:, 0], np.concatenate([r, r]))
    u = rng.normal(size=(50, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    q = quat_z_to(u)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)


def test_colours():
    c = risk_rgb(np.array([np.nan, 0.0, 1.0, 5.0]))
    assert c.dtype == np.uint8 and tuple(c[2]) == tuple(c[3])  # clipped at r = 1
    assert c[2, 0] > c[2, 1] and c[1, 1] > c[2, 1]  # yellow -> red
    assert tuple(srgb_to_linear([255, 0, 128])) == (255, 0, 55)


def test_pair_risks_colour_the_right_capsules():
    robot = {"link3#0": 2, "link5#0": 3, "link6#0": 4}
    labels = ["body1:Spine-Head", "body1:WristRight-HandRight"]
    active = [
        {"robot_capsule": "link5#0", "other": "body1:WristRight-HandRight", "kind": 0, "r": 0.3, "x_robot": [0, 0, 1], "x_other": [0.2, 0, 1]},
        {"robot_capsule": "link6#0", "other": "obstacle1", "kind": 0, "r": 0.5, "x_robot": [0, 0, 1], "x_other": [0.1, 0, 1]},  # unlabelled
        {"robot_capsule": "link3#0", "other": "link6#0", "kind": 1, "r": 0.1, "x_robot": [0, 0, 1], "x_other": [0, 0.1, 1]},
        {"robot_capsule": "elbow", "other": "upper_limit", "kind": 3, "r": 0.9, "x_robot": None, "x_other": None},
    ]
    active = [ActivePair.from_json(a) for a in active]  # the records the snapshot carries
    risk_h, risk_r, p0, p1, cols, best = pair_risks(active, labels, robot, 2, 5)
    assert np.isnan(risk_h[0]) and risk_h[1] == 0.5
    assert risk_r[3] == 0.3 and risk_r[4] == 0.5 and risk_r[2] == 0.1 and np.isnan(risk_r[0])
    assert len(p0) == 3 and best[0] == 0.5  # joint limits have no direction to draw


def test_pair_risks_on_a_real_snapshot():
    """The engine's own pair names reach the person's capsules (exp2: the hand comes close)."""
    from app.runtime.engine import Engine, EngineConfig

    eng = Engine(EngineConfig(rate_hz=500, realtime=False, scenario="exp2", source="sim:exp2"))
    caps = {n: i for i, n in enumerate(eng.robot.capsules.names)}
    hit = 0
    for _ in range(40):
        eng.run_ticks(50)
        snap = eng.snapshot()
        people = [a for a in snap.active or () if a.kind == 0]
        if people:
            risk_h, *_ = pair_risks(snap.active, snap.human.labels, caps, snap.human.count, len(caps))
            assert np.nanmax(risk_h) == max(a.r for a in people)
            hit += 1
    assert hit > 0


def test_status_texts_from_any_snapshot():
    assert "STARTING" in badge_html(None) and "waiting" in status_html(None)
    snap = {"region": "S_Bo", "region_words": "boundary layer: avoidance blends in with the task", "running": True,
            "r_plus_norm": 0.0123, "min_distance_m": 0.18, "sigma_min": 0.004, "params": {"sigma_thre": 0.01, "dbar_C_m": 0.25},
            "active": [{"robot_capsule": "link5#0", "other": "obstacle10", "kind": 0, "r": 0.28, "r_plus": 0.007,
                        "x_robot": [0, 0, 1], "x_other": [0.2, 0, 1]},
                       {"robot_capsule": "elbow", "other": "upper_limit", "kind": 3, "r": 0.1, "r_plus": 0.0003,
                        "x_robot": None, "x_other": None}],
            "loop": {"rate_hz": 1000, "ticks": 1000, "overruns": 30}, "skeleton": {"source": "udp:0.0.0.0:9000", "stale": True,
                                                                               "state": "stale", "frame_age_s": 0.5, "bodies": [1]}}
    b = badge_html(snap)
    assert "BOUNDARY LAYER" in b and "blends" in b
    s = status_html(snap, measured_rate_hz=998.0)
    assert "STALE" in s and "0.5" in s and "link5#0~obstacle10" in s and "in the boundary layer" in s
    assert "0.18 m" in s and "3.0 %" in s
    assert "STOPPED" in badge_html({**snap, "stale_braking": True})


def test_history_window_and_reset():
    h = History(maxlen=None)
    for k in range(400):
        h.append(Snapshot.from_json({"t_s": k / 30.0, "region": "S_Bo" if k % 2 else "S_o", "r_plus_norm": 0.1}))
    w = h.window()
    assert w.shape[0] in (300, 301) and 9.95 <= w[-1, 0] - w[0, 0] <= 10.0
    h.append(Snapshot.from_json({"t_s": 0.0}))  # reset: time went back
    assert len(h.rows) == 1


def test_drive_refusals_and_offsets():
    from app.ui.drives import joint_rows, offsets_html, ports_text, refusal

    assert "--drives" in refusal(None, None)
    assert "do not answer" in refusal(object(), {"_error": "timeout on /dev/ttyUSB0"})
    assert "do not answer" in refusal(object(), {"configured": True, "answering": False, "error": "no reply"})
    assert "shut down" in refusal(object(), {"configured": True, "state": "shut down"})
    assert refusal(object(), {"configured": True, "armed": False, "state": "disarmed"}) is None
    fake = FakeDrives(["shoulder_yaw", "elbow"])
    # before arming nothing is measured or sent: the controller's q is the commanded column
    rows = joint_rows(fake.status(), q_now=[0.5, -0.25])
    assert rows[1]["commanded"] == -0.25 and rows[1]["commanded_is_controller"] and rows[1]["offset"] is None
    assert "not read yet" in offsets_html(fake.status(), [0.5, -0.25])
    assert "/dev/ttyFAKE1 (115200 baud, elbow)" in ports_text(fake.status())
    fake.arm()
    rows = joint_rows(fake.status(), q_now=[0.5, -0.25])
    assert rows[1]["commanded"] == 0.0 and abs(rows[1]["offset"] - 0.01) < 1e-12  # measured - commanded
    assert "+0.57" in offsets_html(fake.status())  # 0.01 rad in degrees


def test_replay_frames_match_replay(tmp_path):
    """The replay viewer's collector re-runs the recording exactly as ``riskspace replay``."""
    from app.runtime.engine import Engine, EngineConfig
    from app.runtime.replay import replay
    from app.ui.replay import collect_frames

    run = tmp_path / "run.mcap"
    eng = Engine(EngineConfig(rate_hz=500, realtime=False, scenario="exp2", source="sim:exp2"))
    eng.start_recording(run)
    eng.run_ticks(600)
    eng.set_params({"k_r": 150.0})
    eng.run_ticks(400)
    eng.stop_recording()
    data = collect_frames(run)
    ref = replay(run)
    assert data.identical and ref.identical
    assert np.array_equal(data.final_q, ref.engine.q) and data.report == ref.report
    assert 50 <= len(data.frames) <= 80 and all(np.diff(data.times) > 0)  # ~30 Hz over 2 s
    assert any(f.params["k_r"] == 150.0 for f in data.frames)
    whatif = collect_frames(run, {"k_r": 150.0})
    assert whatif.max_state_diff_rad > 0 and all(f.params["k_r"] == 150.0 for f in whatif.frames)


# ---------------------------------------------------------------------------- browser
class FakeDrives:
    """The four methods the UI uses (as app.drives.streamer.DriveStreamer), its status layout,
    and a log of calls."""

    def __init__(self, joint_names):
        self.names = joint_names
        self.armed = False
        self.calls: list[str] = []

    def status(self):
        armed = self.armed
        return {"configured": True, "armed": armed, "state": "armed" if armed else "disarmed", "last_stop": None,
                "ports": [{"port": f"/dev/ttyFAKE{i}", "baud": 115200, "joints": [n]} for i, n in enumerate(self.names)],
                "joints": [{"joint": n, "joint_index": i, "port": f"/dev/ttyFAKE{i}",
                            "measured_rad": 0.01 * i if armed else None, "commanded_rad": 0.0 if armed else None,
                            "following_error_rad": None, "offset_counts": 1000} for i, n in enumerate(self.names)]}

    def arm(self):
        self.calls.append("arm")
        self.armed = True
        return self.status()

    def disarm(self):
        self.calls.append("disarm")
        self.armed = False
        return self.status()

    def estop(self):
        self.calls.append("estop")
        self.armed = False
        return self.status()


def _wait(pred, timeout_s=8.0, period_s=0.1):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    return pred()


@pytest.fixture(scope="module")
def live():
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip(f"browser tests need Debian's Chromium at {CHROMIUM} (apt-get install -y chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="browser tests need the playwright Python package")
    from app.runtime.engine import Engine, EngineConfig
    from app.ui.app import UiServer

    eng = Engine(EngineConfig(rate_hz=500, realtime=True, scenario="exp2", source="sim:exp2"))
    eng.start()
    drives = FakeDrives(list(eng.robot.joint_names))
    ui = pw = browser = None
    try:
        ui = UiServer(eng, host="127.0.0.1", port=0, token=TOKEN, drives=drives, lock_changes=True)  # as beyond loopback
        pw = sync_api.sync_playwright().start()
        browser = pw.chromium.launch(executable_path=CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium"),
                                     headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        # software WebGL is slow on small CI machines: render at half resolution (viser's fixedDpr)
        page.goto(f"http://127.0.0.1:{ui.port}/?fixedDpr=0.5")
        yield {"engine": eng, "ui": ui, "page": page, "drives": drives, "browser": browser}
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        if ui is not None:
            ui.stop()
        eng.stop()


# The live page re-renders its 3D view ~30 times a second; in software WebGL that keeps the page
# busy, and Playwright's actionability checks (element stable over two animation frames) and its
# input pipeline then take seconds per click. The elements are plain and visible: buttons and
# checkboxes get a DOM click (dispatch_event), tabs and fills skip the checks (force=True).


def _tab(page, name):
    page.locator(f"[role=tab][title='{name}']").first.click(force=True)
    page.wait_for_timeout(300)


def test_page_loads_with_status(live):
    page, ui = live["page"], live["ui"]
    assert ui.port > 0
    page.wait_for_selector("text=closest person", timeout=20_000)
    body = _wait(lambda: (lambda t: t if "measured" in t else "")(page.inner_text("body")), 8.0)
    for text in ("STOP", "closest person", "σ_min", "σ_thre", "‖r₊‖", "active pairs", "loop", "overruns", "skeleton",
                 "sim:exp2", "frame age", "recording", "drives", "Plots", "tracking error"):
        assert text.lower() in body.lower(), text
    assert any(w in body for w in ("FREE", "BOUNDARY LAYER", "PARTLY AVOIDING", "AVOIDING"))
    assert not ui.errors, ui.errors[0]


def test_scene_renders(live):
    from PIL import Image

    page = live["page"]
    page.wait_for_timeout(4000)  # software WebGL: let the meshes arrive and the fade-in finish
    png = page.screenshot()
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "ui.png").write_bytes(png)
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=float)
    scene = img[150:900, 420:1160]  # between the plots (left) and the controls (right)
    assert scene.std() > 12.0, f"the 3D view looks blank (pixel std {scene.std():.1f})"
    r, g, b = scene[..., 0], scene[..., 1], scene[..., 2]
    orange = (r > 150) & (g > 70) & (g < 200) & (b < 110) & (r - b > 90)  # the arm's meshes
    assert orange.sum() > 300, f"the arm is not visible ({orange.sum()} orange pixels)"
    person = (np.abs(r - g) < 30) & (b - r > 8) & (r < 200) & (r > 60)  # the person's grey-blue capsules
    assert person.sum() > 2000, f"the person is not visible ({person.sum()} pixels)"


def test_locked_until_the_token_is_typed(live):
    """Bound beyond loopback, a browser's changes need the token, as the API's do: until it is
    typed, that browser's controls are read-only (STOP stays open). The server drops whatever a
    locked browser sends anyway: tests/test_security_web.py sends it over a raw websocket."""
    page, ui, eng = live["page"], live["ui"], live["engine"]
    page.get_by_text("Locked — type the token").wait_for(timeout=15_000)
    _tab(page, "Tune")
    thumb = page.locator(f'[id="{ui.element_id(ui.tuning.controls["dbar_C_m"])}"] [role=slider]')
    exact = page.locator(f'[id="{ui.element_id(ui.tuning.controls["sigma_thre:exact"])}"]')
    assert _wait(lambda: thumb.get_attribute("aria-disabled") == "true")
    assert exact.is_disabled() and page.get_by_role("button", name="defaults", exact=True).is_disabled()
    assert page.get_by_role("button", name="STOP").is_enabled()
    box = page.locator(f"xpath=//label[@for='{ui.element_id(ui.unlock_elements['token'])}']/../../following-sibling::div//input")
    box.fill("wrong", force=True)
    page.get_by_role("button", name="unlock").dispatch_event("click")
    page.get_by_text("this browser stays read-only").first.wait_for(timeout=15_000)
    assert thumb.get_attribute("aria-disabled") == "true"
    box.fill(TOKEN, force=True)
    page.get_by_role("button", name="unlock").dispatch_event("click")
    page.get_by_text("Locked — type the token").wait_for(state="detached", timeout=15_000)
    assert _wait(lambda: thumb.get_attribute("aria-disabled") != "true")
    assert _wait(lambda: exact.is_enabled())


def test_slider_in_page_sets_engine_param(live):
    page, ui, eng = live["page"], live["ui"], live["engine"]
    _tab(page, "Tune")
    before = eng.params["dbar_C_m"]
    thumb = page.locator(f'[id="{ui.element_id(ui.tuning.controls["dbar_C_m"])}"] [role=slider]')
    thumb.focus()
    for _ in range(5):
        page.keyboard.press("ArrowRight")
    assert _wait(lambda: eng.params["dbar_C_m"] > before + 0.04), eng.params["dbar_C_m"]
    assert abs(eng.params["dbar_C_m"] - (before + 0.05)) < 1e-6
    # the exact-value box of the logarithmic sigma_thre slider, and a refusal
    box = page.locator(f'[id="{ui.element_id(ui.tuning.controls["sigma_thre:exact"])}"]')
    box.fill("0.05", force=True)
    box.press("Tab")
    assert _wait(lambda: eng.params["sigma_thre"] == 0.05), eng.params["sigma_thre"]
    box.fill("5", force=True)
    box.press("Tab")
    refusal = page.get_by_text("refused — sigma_thre").first  # the Tune tab's message line
    refusal.wait_for(timeout=15_000)
    msg = refusal.inner_text()
    assert "sigma_thre" in msg and "[1e-06, 1]" in msg, msg
    assert eng.params["sigma_thre"] == 0.05
    assert _wait(lambda: box.input_value() == "0.05"), box.input_value()  # the box went back


def test_api_change_shows_in_page(live):
    page, ui, eng = live["page"], live["ui"], live["engine"]
    _tab(page, "Tune")
    eng.set_params({"dbar_C_m": 0.4, "k_r": 400.0})
    thumb = page.locator(f'[id="{ui.element_id(ui.tuning.controls["dbar_C_m"])}"] [role=slider]')
    assert _wait(lambda: thumb.get_attribute("aria-valuenow") == "0.4"), thumb.get_attribute("aria-valuenow")
    page.get_by_text("ω_n = 20 rad/s").wait_for(timeout=15_000)
    assert eng.params["dbar_C_m"] == 0.4 and eng.params["k_r"] == 400.0  # no echo came back as a change
    _tab(page, "Status")
    page.get_by_text("buffer d̄_C 0.4 m").wait_for(timeout=15_000)


def test_drive_toggle_confirms_and_stop_disarms(live):
    page, ui, eng, drives = live["page"], live["ui"], live["engine"], live["drives"]
    _tab(page, "Drives")
    box = page.locator(f'[id="{ui.element_id(ui.drive_panel.toggle)}"]')
    dialog = page.get_by_role("dialog")
    box.dispatch_event("click")
    dialog.get_by_text("Stream to the drives?").wait_for(timeout=15_000)
    text = dialog.inner_text()
    assert "/dev/ttyFAKE0" in text and "offset" in text and "elbow" in text  # ports and per-joint offsets
    assert "not read yet" in text  # before arming: the drives' positions are read by arm()
    assert drives.calls == [] and not box.is_checked()
    dialog.get_by_role("button", name="Cancel").dispatch_event("click")
    dialog.wait_for(state="detached", timeout=15_000)
    assert drives.calls == [] and not box.is_checked() and ui.drive_panel.toggle.value is False
    # this browser typed the token in its unlock box (test_locked_until_the_token_is_typed): no token asked again
    # (a browser that did not: tests/test_security_web.py)
    box.dispatch_event("click")
    dialog.get_by_text("Stream to the drives?").wait_for(timeout=15_000)
    assert dialog.locator("input").count() == 0
    dialog.get_by_role("button", name="Arm and stream").dispatch_event("click")
    assert _wait(lambda: drives.calls == ["arm"]), drives.calls
    dialog.wait_for(state="detached", timeout=15_000)
    assert _wait(lambda: box.is_checked())
    # STOP: estop at once, toggle off, controller paused
    page.get_by_role("button", name="STOP").dispatch_event("click")
    assert _wait(lambda: "estop" in drives.calls), drives.calls
    assert _wait(lambda: not box.is_checked())
    assert _wait(lambda: eng.snapshot().get("running") is False)
    eng.run_action("start")


def test_replay_viewer_page(live, tmp_path):
    """Last: the shared page leaves the live UI for the replay viewer."""
    from app.runtime.engine import Engine, EngineConfig
    from app.ui.replay import ReplayViewer, collect_frames

    run = tmp_path / "run.mcap"
    eng = Engine(EngineConfig(rate_hz=500, realtime=False, scenario="exp2", source="sim:exp2"))
    eng.start_recording(run)
    eng.run_ticks(1000)
    eng.stop_recording()
    viewer = ReplayViewer(collect_frames(run), port=0)
    try:
        page = live["page"]
        page.goto(f"http://127.0.0.1:{viewer.port}/?fixedDpr=0.5")
        page.get_by_text("Timeline").wait_for(timeout=20_000)
        page.get_by_text("frame 1/").wait_for(timeout=15_000)
        page.get_by_role("button", name="play").dispatch_event("click")
        assert _wait(lambda: viewer._shown > 10, 8.0), viewer._shown
        page.get_by_text("closest person").wait_for(timeout=15_000)
        assert "frame" in page.inner_text("body")
    finally:
        viewer.stop()


def test_status_shows_the_ssm_margin_and_what_the_limits_cut():
    from app.ui.status import risk_html

    snap = {"params": {"ssm": True, "dbar_C_m": 0.25, "sigma_thre": 0.01}, "ssm_margin_m": -0.02, "ssm_scale": 0.0,
            "saturation": {"bound": "speed", "joint": "wrist_pitch", "task_scale": 0.4, "avoidance_scale": 1.0}}
    html = risk_html(snap)
    assert "SSM margin" in html and "protective stop" in html and "task at 0 %" in html
    assert "speed limit wrist_pitch: task ×0.40" in html
    assert "SSM margin" not in risk_html({**snap, "params": {"ssm": False}})
