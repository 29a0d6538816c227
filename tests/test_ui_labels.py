"""Labels that tell the truth (issue 11), in real headless Chromium: the tab title, the
software-WebGL notice that goes away, the "starting…" page while the kernels compile, "waiting for
the first frame" (not STALE) before a live source's first frame and on the replay's frame 1, and
no empty plots there."""

from __future__ import annotations

import pytest

from tests.test_ui import _wait
from tests.test_ui_sync import _page, headless_chromium

pytestmark = pytest.mark.realtime  # a browser, sockets and threads: run apart (.ci/run)


@pytest.fixture(scope="module")
def browser():
    with headless_chromium() as b:
        yield b


def _engine(**kw):
    from app.runtime.engine import Engine, EngineConfig

    cfg = {"rate_hz": 500, "realtime": False, "scenario": "exp2", "source": "sim:exp2", **kw}
    return Engine(EngineConfig(**cfg))


def test_page_html_gets_the_title_and_the_notice_script():
    from app.ui.page import page_html

    raw = "<html><head><title>Viser</title></head><body></body></html>"
    out = page_html(raw, "riskspace")
    assert "<title>riskspace</title>" in out and "Viser</title>" not in out
    assert "Software WebGL rendering detected" in out and out.count("<script>") == 1
    assert page_html(out, "riskspace") == out  # idempotent
    assert "<title>a &lt;b&gt;</title>" in page_html(raw, "a <b>")


def test_tab_title_and_the_software_webgl_notice_goes_away(browser):
    from app.ui.app import UiServer
    from app.ui.page import NOTICE_SHOWN_S, NOTICE_TITLE

    ui = UiServer(_engine(), port=0)
    page = _page(browser, ui.port)
    try:
        assert page.title() == "riskspace"
        notice = page.get_by_text(NOTICE_TITLE)
        try:
            notice.wait_for(timeout=15_000)  # swiftshader: viser shows it
        except Exception:  # noqa: BLE001 - a GPU browser never shows it: nothing to dismiss
            pytest.skip("this Chromium renders WebGL on a GPU: no software-WebGL notice")
        notice.wait_for(state="detached", timeout=int((NOTICE_SHOWN_S + 10) * 1000))
        page.get_by_text("closest person").wait_for(timeout=20_000)  # the page itself stays
    finally:
        page.close()
        ui.stop()


def test_the_page_says_starting_until_the_engine_is_attached(browser):
    """``UiServer.starting`` is up before the engine (the kernels compile on a first run); the
    open page fills in on ``attach``, without a reload."""
    from app.ui.app import STARTING_WORDS, UiServer

    ui = UiServer.starting(port=0)
    page = _page(browser, ui.port)
    try:
        page.get_by_text("STARTING…").wait_for(timeout=20_000)
        assert STARTING_WORDS.split(";")[0] in page.inner_text("body")
        assert page.title() == "riskspace"
        assert _wait(lambda: "STARTING… 2 s" in page.inner_text("body") or "STARTING… 3 s" in page.inner_text("body"), 8.0)
        eng = _engine()
        eng.running = True
        ui.attach(eng)
        eng.run_ticks(200)
        page.get_by_text("closest person").wait_for(timeout=20_000)
        assert _wait(lambda: "STARTING" not in page.inner_text("body"), 10.0)
        assert not ui.errors
    finally:
        page.close()
        ui.stop()


def test_a_live_source_before_its_first_frame_is_waiting_not_stale(browser):
    from app.sim.human import human_joints
    from app.ui.app import UiServer
    from tests.test_runtime import _frame

    eng = _engine(scenario=None, source="udp:127.0.0.1:0", stale_after_s=0.2)
    eng.running = True
    eng.run_ticks(50)
    snap = eng.snapshot()
    assert snap.stale_braking and snap.skeleton.stale and snap.skeleton.state == "waiting"  # the loop holds the arm
    ui = UiServer(eng, port=0)
    page = _page(browser, ui.port)
    try:
        page.get_by_text("waiting for the first frame").first.wait_for(timeout=20_000)
        body = page.inner_text("body")
        assert "WAITING" in body and "STALE" not in body and "STOPPED" not in body
        # frames come, then stop: now it is stale, and says so in red
        for i in range(10):
            eng.push_frame(_frame(i / 30.0, human_joints([2.5, 0.0, 0.0])), "test")
            eng.run_ticks(16)
        assert eng.snapshot().skeleton.state == "tracking"
        eng.run_ticks(200)  # 0.4 s without a frame
        assert eng.snapshot().skeleton.state == "stale"
        page.get_by_text("STALE — last frame").wait_for(timeout=20_000)
        assert "SKELETON STALE" in page.inner_text("body") and "STOPPED" in page.inner_text("body")
    finally:
        page.close()
        ui.stop()


def test_replay_frame_1_waits_and_shows_no_empty_plots(browser, tmp_path):
    from app.ui.replay import ReplayViewer, collect_frames

    run = tmp_path / "run.mcap"
    eng = _engine()
    eng.running = True
    eng.start_recording(run)
    eng.run_ticks(600)
    eng.stop_recording()
    data = collect_frames(run)
    first = data.frames[0]
    assert first.skeleton.state == "waiting" and first.skeleton.frames == 0  # the recorded frames come at their ticks
    viewer = ReplayViewer(data, port=0)
    page = _page(browser, viewer.port)
    try:
        page.get_by_text("frame 1/").wait_for(timeout=20_000)
        page.get_by_text("closest person").wait_for(timeout=20_000)
        body = page.inner_text("body")
        assert "STALE" not in body and "waiting for the first frame" in body
        assert "the plots start with" in body and page.locator(".uplot").count() == 0  # no empty 0-100 axes
        assert page.title() == "riskspace replay"
        page.get_by_role("button", name="play").dispatch_event("click")
        assert _wait(lambda: viewer._shown > 10, 10.0)
        assert _wait(lambda: page.locator(".uplot").count() == 4, 10.0)  # the four plots, with data
    finally:
        page.close()
        viewer.stop()


def test_status_words_for_each_tracking_state():
    from app.runtime.contracts import Snapshot
    from app.ui.status import badge_html, status_html

    base = {"t_s": 1.0, "tick": 500, "q": [0.0] * 6, "qd": [0.0] * 6, "running": True}
    words = {}
    for state, stale in (("simulated", False), ("waiting", True), ("tracking", False), ("stale", True)):
        snap = Snapshot.from_json({**base, "stale_braking": stale,
                                   "skeleton": {"source": "x", "state": state, "stale": stale, "frames": 5,
                                                "frame_age_s": None if state == "waiting" else 0.5}})
        words[state] = status_html(snap, scene_tick=500) + badge_html(snap)
    assert "STALE" in words["stale"] and "STOPPED" in words["stale"]
    for state in ("simulated", "waiting", "tracking"):
        assert "STALE" not in words[state] and "STOPPED" not in words[state], state
    assert "waiting for the first frame" in words["waiting"] and "WAITING" in words["waiting"]
    assert "never stale" in words["simulated"] and "scene tick 500" in words["simulated"]
