"""One snapshot, one pose (issue 11): what the live UI draws in real headless Chromium.

The arm moves (the simulated person exp2 reaches for it) and, on several frames, the scene's own
node data — what viser holds and sends for each node — is checked against itself and against the
snapshot it was drawn from:

* every arm mesh and every robot capsule are posed by the same kind of property (instance
  transforms, applied by the browser in one commit), and the capsule end points expressed in
  their link mesh's pose are the capsule's constant link-frame points: mesh pose = capsule pose;
* the risk lines start on the drawn robot capsules (the witness point on the axis);
* the Status panel's ``scene tick N`` (read from the page) is the tick the scene was drawn from,
  and its pair count, the badge and the scene come from that same snapshot;
* with the loop running in real time, the view lags the loop by fewer than 0.2 s of ticks.

The engine runs headless (``realtime=False``: the test advances it tick by tick), except in the
lag test, which needs the real loop.
"""

from __future__ import annotations

import contextlib
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from tests.test_ui import ARGS, CHROMIUM, _rot, _wait

pytestmark = pytest.mark.realtime  # a browser, sockets and threads: run apart (.ci/run)


def _chromium():
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip(f"browser tests need Debian's Chromium at {CHROMIUM} (apt-get install -y chromium)")
    return CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")


@contextlib.contextmanager
def headless_chromium():
    """Debian's Chromium through Playwright (software WebGL), or a skip where either is missing."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="browser tests need the playwright Python package")
    exe = _chromium()
    pw = sync_api.sync_playwright().start()
    b = pw.chromium.launch(executable_path=exe, headless=True, args=ARGS)
    try:
        yield b
    finally:
        b.close()
        pw.stop()


@pytest.fixture(scope="module")
def browser():
    with headless_chromium() as b:
        yield b


def _page(browser, port: int):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(f"http://127.0.0.1:{port}/?fixedDpr=0.5")  # software WebGL: half resolution
    return page


def _scene_tick_in_page(page) -> int | None:
    m = re.search(r"scene tick (\d+)", page.inner_text("body"))
    return int(m.group(1)) if m else None


# ---------------------------------------------------------------------------- the scene's own data
def _cylinders(capset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """End points a, b and radii of a CapsuleSet, read back from its cylinder node's instances."""
    h = capset._cyl
    pos = np.asarray(h.batched_positions, float).reshape(-1, 3)
    wxyz = np.asarray(h.batched_wxyzs, float).reshape(-1, 4)
    scl = np.asarray(h.batched_scales, float).reshape(-1, 3)
    a, b = [], []
    for p, q, s in zip(pos, wxyz, scl):
        half = _rot(q / np.linalg.norm(q)) @ np.array([0.0, 0.0, s[2] / 2.0])
        a.append(p - half)
        b.append(p + half)
    return np.asarray(a), np.asarray(b), scl[:, 0]


def _mesh_poses(arm) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(pinocchio frame id, R, t) of every arm mesh node, from its instance transform."""
    out = []
    for fid, h in arm.meshes:
        q = np.asarray(h.batched_wxyzs, float).reshape(-1, 4)[0]
        t = np.asarray(h.batched_positions, float).reshape(-1, 3)[0]
        out.append((fid, _rot(q / np.linalg.norm(q)), t))
    return out


def check_one_pose(ui) -> dict:
    """The scene's nodes agree with each other and with the snapshot they were drawn from.
    Returns what it checked (counts), for the caller's own assertions."""
    with ui.frame_lock:  # between two frames: the view as it was sent
        return _check_one_pose(ui)


def _check_one_pose(ui) -> dict:
    scene, robot = ui.scene, ui.robot
    snap = scene.snapshot
    model, caps = robot.model, robot.capsules
    a_w, b_w, r_w = _cylinders(scene.robot_capsules)
    n = len(caps.names)
    np.testing.assert_allclose(r_w[:n], caps.radius_m, atol=1e-6)
    poses = _mesh_poses(scene.arm)
    assert poses, "no arm meshes in the scene"
    checked = 0
    for fid, R_f, t_f in poses:
        joint = model.frames[fid].parentJoint
        jMf = model.frames[fid].placement  # the link frame in its joint's frame (constant)
        # the joint's pose as the mesh node says it: oMj = oMf * fMj
        R_j = R_f @ jMf.rotation.T
        t_j = t_f - R_j @ jMf.translation
        for c in np.flatnonzero(caps.link == joint):
            # the capsule node's end points, in the joint frame the mesh node implies, are the
            # capsule's constant link-frame points: the mesh and the capsule share one pose
            np.testing.assert_allclose(R_j.T @ (a_w[c] - t_j), caps.a_link_m[c], atol=2e-4)
            np.testing.assert_allclose(R_j.T @ (b_w[c] - t_j), caps.b_link_m[c], atol=2e-4)
            checked += 1
    # ... and that pose is the snapshot's q (the UI's own forward kinematics)
    kin = robot.kinematics(snap.q_rad, snap.qd_rad_s)
    A, B = robot.capsules_world(kin)
    np.testing.assert_allclose(a_w[:n], A, atol=2e-4)
    np.testing.assert_allclose(b_w[:n], B, atol=2e-4)
    # the risk lines start on the drawn robot capsules (the witness point lies on its axis)
    pts = np.asarray(scene.risk._h.points, float).reshape(-1, 2, 3)
    drawn = [a for a in (snap.active or ()) if a.x_robot_m is not None and a.x_other_m is not None]
    index = {name: i for i, name in enumerate(caps.names)}
    for k, pair in enumerate(drawn):
        np.testing.assert_allclose(pts[k, 0], pair.x_robot_m, atol=1e-5)
        np.testing.assert_allclose(pts[k, 1], pair.x_other_m, atol=1e-5)
        i = index[pair.robot_capsule]
        ab = b_w[i] - a_w[i]
        s = np.clip(np.dot(pts[k, 0] - a_w[i], ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
        gap = np.linalg.norm(pts[k, 0] - (a_w[i] + s * ab))
        assert gap < 3e-3, f"risk line of {pair.label} starts {gap * 1e3:.1f} mm off its capsule's axis"
    # the rest of the update is of the same snapshot: the pair table, the badge, scene tick N
    finite = [a for a in (snap.active or ()) if np.isfinite(a.r)]
    assert f"active pairs ({len(finite)})" in ui.status.content
    assert f"scene tick {snap.tick}" in ui.status.content
    from app.ui.status import REGION_TITLES

    assert REGION_TITLES[snap.region] in ui.badge.content or "STOPPED" in ui.badge.content
    return {"capsules": checked, "lines": len(drawn), "pairs": len(finite)}


# ---------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def headless_ui(browser):
    from app.runtime.engine import Engine, EngineConfig
    from app.ui.app import UiServer

    eng = Engine(EngineConfig(rate_hz=500, realtime=False, scenario="exp2", source="sim:exp2"))
    eng.running = True
    ui = UiServer(eng, port=0)
    page = _page(browser, ui.port)
    try:
        page.get_by_text("closest person").wait_for(timeout=30_000)
        yield eng, ui, page
    finally:
        page.close()
        ui.stop()


def test_mesh_and_capsule_poses_are_one_on_every_frame(headless_ui):
    """The arm moves; on 8 frames the scene's mesh poses equal its capsule poses, the risk lines
    start on the capsules, and the page's ``scene tick N`` is the tick they were drawn from."""
    eng, ui, page = headless_ui
    q_seen, lines, pairs = [], 0, 0
    for _ in range(8):
        eng.run_ticks(60)  # 0.12 s of the reach: the arm moves between frames
        tick = eng.snapshot().tick
        assert _wait(lambda tick=tick: ui.scene.tick == tick, 10.0), (ui.scene.tick, tick)
        got = check_one_pose(ui)
        assert got["capsules"] == len(ui.robot.capsules.names)  # every capsule sits on a mesh's link
        lines += got["lines"]
        pairs += got["pairs"]
        q_seen.append(ui.scene.snapshot.q_rad)
        # the browser shows the Status of that same tick
        assert _wait(lambda tick=tick: _scene_tick_in_page(page) == tick, 10.0), (_scene_tick_in_page(page), tick)
    assert np.max(np.abs(np.diff(q_seen, axis=0))) > 1e-3, "the arm did not move"
    assert pairs > 0 and lines > 0, "exp2 never came close: nothing to check the risk lines on"
    assert not ui.errors, ui.errors[0]


def test_everything_that_moves_is_posed_the_same_way(headless_ui):
    """viser's browser applies a scene node's own pose at once but instance properties a React
    commit later: had the meshes (or the tool/target balls) been posed through node poses they
    would run a frame ahead of the capsules. Their node poses never move; instance data does."""
    eng, ui, _page = headless_ui
    before = [(np.asarray(h.batched_positions).copy(), h.position, h.wxyz) for _, h in ui.scene.arm.meshes]
    eng.run_ticks(100)
    tick = eng.snapshot().tick
    assert _wait(lambda: ui.scene.tick == tick, 10.0)
    moved = 0
    for (p0, pos0, wxyz0), (_, h) in zip(before, ui.scene.arm.meshes):
        assert tuple(h.position) == tuple(pos0) == (0.0, 0.0, 0.0) and tuple(h.wxyz) == tuple(wxyz0)
        moved += not np.allclose(p0, h.batched_positions)
    assert moved > 0
    for ball in (ui.scene.tool, ui.scene.target):
        assert tuple(ball.handle.position) == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(ui.scene.tool.position, ui.scene.snapshot.tool_m, atol=1e-6)


def test_reset_clears_the_plots_and_the_trails(headless_ui):
    eng, ui, page = headless_ui
    eng.run_ticks(300)
    tick = eng.snapshot().tick
    assert _wait(lambda: ui.scene.tick == tick and ui.plots.shown, 10.0)
    trail = np.asarray(ui.scene.tool_trail._h.points).reshape(-1, 2, 3)
    assert np.ptp(trail.reshape(-1, 3), axis=0).max() > 1e-3  # a trail is drawn
    eng.run_action("reset")
    eng.running = True
    eng.run_ticks(1)
    assert _wait(lambda: ui.scene.tick is not None and ui.scene.tick <= 1, 10.0), ui.scene.tick
    assert _wait(lambda: not ui.plots.shown, 5.0)  # the old 10 s are gone: "the plots start with ..."
    trail = np.asarray(ui.scene.tool_trail._h.points).reshape(-1, 3)
    assert np.ptp(trail, axis=0).max() < 1e-9  # every segment collapsed: no old trail
    assert len(ui.history.rows) <= 1
    page.get_by_text("the plots start with").wait_for(timeout=10_000)
    eng.run_ticks(200)
    assert _wait(lambda: ui.plots.shown, 10.0)  # and they come back with the new run


def test_a_scenario_switch_while_paused_names_it_and_is_never_stale(headless_ui):
    eng, ui, page = headless_ui
    eng.running = False
    eng.load_scenario("walkby")
    eng.run_ticks(40)  # paused: the loop publishes the held state
    snap = eng.snapshot()
    assert snap.skeleton.source == "sim:walkby" and snap.skeleton.state == "simulated" and not snap.skeleton.stale
    assert _wait(lambda: ui.scene.tick == snap.tick and "sim:walkby" in ui.status.content, 10.0)
    assert _wait(lambda: "sim:walkby" in page.inner_text("body"), 10.0)
    body = page.inner_text("body")
    assert "STALE" not in body and "STOPPED" not in body
    assert "waiting for the first frame" in body  # no frame of walkby yet: said, not alarmed
    assert "scenario walkby" in body
    eng.running = True
    eng.run_ticks(100)
    assert _wait(lambda: "simulated person (never stale)" in page.inner_text("body"), 10.0)


def test_the_view_lags_the_real_loop_by_less_than_0_2_s(browser):
    """With the loop running in real time (in its own process, as ``serve`` runs it), the scene
    tick in the page trails the loop's newest tick by fewer than 0.2 s worth of ticks."""
    from app.runtime.engine import EngineConfig
    from app.runtime.process import EngineProcess
    from app.ui.app import UiServer

    rate = 500
    eng = EngineProcess(EngineConfig(rate_hz=rate, realtime=True, scenario="exp2", source="sim:exp2"))
    ui = UiServer(eng, port=0)
    page = _page(browser, ui.port)
    try:
        page.get_by_text("closest person").wait_for(timeout=30_000)
        lags = []
        for _ in range(10):
            time.sleep(0.3)
            scene_tick = ui.scene.tick
            loop_tick = eng.robot_state()["tick"]
            lags.append(loop_tick - scene_tick)
            check_one_pose(ui)
        shown = _wait(lambda: _scene_tick_in_page(page), 10.0)
        assert shown is not None and shown <= eng.robot_state()["tick"]
        lag_s = np.median(lags) / rate
        assert 0 <= np.min(lags) and lag_s < 0.2, f"the view lags the loop by {lag_s:.3f} s ({lags} ticks)"
    finally:
        page.close()
        ui.stop()
        eng.stop()
