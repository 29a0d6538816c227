"""Issue 9 (web half): Origin and Host checks on the UI websocket and the HTTP API, the UI gate
enforced on the server per browser, commands refused while the drives are armed, and the small
bounds (names, body sizes, unknown fields). Everything over real loopback sockets: the
``websockets`` client for the UI, raw HTTP for the API."""

from __future__ import annotations

import asyncio
import http.client
import json
import time

import httpx
import msgspec
import pytest
import viser
import websockets
import zstandard
from viser import _messages as vm

from app.api.server import ApiServer, create_app
from app.runtime.engine import Engine, EngineConfig
from tests.test_ui import FakeDrives

pytestmark = pytest.mark.realtime  # real sockets, threads, ptys or a browser: run apart (.ci/run)

SUBPROTOCOL = f"viser-v{viser.__version__}"
TOKEN = "t0ken-for-tests"


def _decode(frame: bytes) -> list[dict]:
    """One server->browser websocket frame (viser 1.1.1 layout) -> its messages."""
    n_inner = int.from_bytes(frame[:8], "little")
    n_comp = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + n_comp], max_output_size=n_inner)
    return list(msgspec.msgpack.decode(inner)["messages"])


async def _ws_open(port: int, origin: str | None, host: str | None = None):
    """A real websocket client on loopback; ``host``: the name in the URL (the Host header)."""
    headers = {} if origin is None else {"Origin": origin}
    return await websockets.connect(f"ws://{host or f'127.0.0.1:{port}'}", subprotocols=[SUBPROTOCOL], additional_headers=headers,
                                    host="127.0.0.1", port=port, open_timeout=10, max_size=None)


def _in_thread(coro_fn):
    """asyncio.run in its own thread (Playwright's sync API owns this thread's event loop)."""
    import threading

    out: dict = {}

    def run():
        try:
            asyncio.run(coro_fn())
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            out["exc"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join(60)
    if "exc" in out:
        raise out["exc"]


def _raw_http(port: int, method: str, path: str, headers: dict, body: bytes | None = None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
    for k, v in headers.items():
        conn.putheader(k, v)
    if body is not None:
        conn.putheader("Content-Length", str(len(body)))
    conn.endheaders()
    if body is not None:
        conn.send(body)
    r = conn.getresponse()
    data = r.read()
    conn.close()
    return r.status, data


# ---------------------------------------------------------------------------- the UI websocket
@pytest.fixture(scope="module")
def ui():
    from app.ui.app import UiServer

    eng = Engine(EngineConfig(rate_hz=200, realtime=True, scenario="exp2", source="sim:exp2"))
    eng.start()
    server = UiServer(eng, host="127.0.0.1", port=0, token=TOKEN, lock_changes=True, allow_origins=("http://ops.example:9999",))
    yield {"engine": eng, "ui": server}
    server.stop()
    eng.stop()


def test_ui_websocket_refuses_a_foreign_origin(ui):
    port = ui["ui"].port

    async def go():
        with pytest.raises(websockets.exceptions.InvalidStatus) as e:
            await _ws_open(port, "http://evil.example")
        assert e.value.response.status_code == 403
        with pytest.raises(websockets.exceptions.InvalidStatus) as e:
            await _ws_open(port, "null")
        assert e.value.response.status_code == 403
        # its own origin, an --allow-origin entry, and no Origin at all are served
        for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", "http://ops.example:9999", None):
            ws = await _ws_open(port, origin)
            first = _decode(await asyncio.wait_for(ws.recv(), 10))
            assert first, origin
            await ws.close()

    _in_thread(go)


def test_ui_refuses_a_foreign_host(ui):
    port = ui["ui"].port

    async def go():
        with pytest.raises(websockets.exceptions.InvalidStatus) as e:
            await _ws_open(port, None, host=f"rebound.example:{port}")
        assert 400 <= e.value.response.status_code < 500

    _in_thread(go)
    status, _ = _raw_http(port, "GET", "/", {"Host": f"rebound.example:{port}"})
    assert 400 <= status < 500
    status, body = _raw_http(port, "GET", "/", {"Host": f"127.0.0.1:{port}"})
    assert status == 200 and b"<html" in body.lower()
    status, _ = _raw_http(port, "GET", "/", {"Host": "127.0.0.1:1"})  # the right name, the wrong port
    assert 400 <= status < 500


# ---------------------------------------------------------------------------- the UI gate, per browser
def _encode(msg) -> bytes:
    return msgspec.msgpack.encode(msg.as_serializable_dict([]))


CAMERA = vm.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(2.0, 2.0, 2.0), fov=1.0, near=0.01, far=100.0,
                                image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))


class Browser:
    """A scripted viser client over a real websocket: it sends what the page would send and keeps
    every message the server sends it."""

    def __init__(self, port: int, origin: str):
        self.port, self.origin = port, origin
        self.seen: list[dict] = []

    async def __aenter__(self):
        self.ws = await _ws_open(self.port, self.origin)
        await self.ws.send(_encode(CAMERA))  # viser counts a browser as connected after its first camera message
        return self

    async def __aexit__(self, *exc):
        await self.ws.close()

    async def send(self, msg):
        await self.ws.send(_encode(msg))

    async def until(self, pred, timeout_s: float = 15.0, since: int = 0):
        """Read frames until a message (the ``since``-th seen or later) satisfies ``pred``."""
        checked = since
        async with asyncio.timeout(timeout_s):
            while True:
                for m in self.seen[checked:]:
                    if pred(m):
                        return m
                checked = len(self.seen)
                self.seen.extend(_decode(await self.ws.recv()))

    async def drain(self, timeout_s: float = 0.5):
        try:
            async with asyncio.timeout(timeout_s):
                while True:
                    self.seen.extend(_decode(await self.ws.recv()))
        except TimeoutError:
            pass


def _updates(uuid):
    return lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid


def test_locked_browser_changes_are_never_stored_or_broadcast(ui):
    """Beyond loopback: a browser without the token moves a slider; viser would store the value and
    send it to every browser before any callback runs. The guard drops it first: the engine, the
    stored value and the other browser never see it, and that browser is told the stored value."""
    eng, server = ui["engine"], ui["ui"]
    slider = server.tuning.controls["dbar_C_m"]
    uuid = server.element_id(slider)
    before_engine, before_shown = eng.params["dbar_C_m"], slider.value
    origin = f"http://127.0.0.1:{server.port}"

    async def go():
        async with Browser(server.port, origin) as attacker, Browser(server.port, origin) as operator:
            await attacker.until(lambda m: m.get("type") == "GuiSliderMessage" and m.get("uuid") == uuid)
            await operator.until(lambda m: m.get("type") == "GuiSliderMessage" and m.get("uuid") == uuid)
            # shown read-only to a locked browser (only to it: the stored props are unchanged)
            await attacker.until(lambda m: _updates(uuid)(m) and m["updates"].get("disabled") is True)
            mark = len(attacker.seen)
            await attacker.send(vm.GuiUpdateMessage(uuid, {"value": 0.9}))
            back = await attacker.until(_updates(uuid), since=mark)  # only to that browser: the stored value
            assert back["updates"]["value"] == pytest.approx(before_shown)
            # other props are the server's, from anyone
            await attacker.send(vm.GuiUpdateMessage(uuid, {"disabled": True, "value": 0.8}))
            await attacker.send(vm.ShareUrlRequest())  # a public tunnel: never
            await operator.drain()
            assert not any(_updates(uuid)(m) and m["updates"].get("value") in (0.9, 0.8) for m in operator.seen)

    _in_thread(go)
    assert eng.params["dbar_C_m"] == before_engine
    assert slider.value == before_shown and not slider.disabled
    assert server.server._share_tunnel is None


def test_unlocked_browser_changes_apply(ui):
    """The same browser, once it typed the token in its own unlock box, changes the engine."""
    eng, server = ui["engine"], ui["ui"]
    slider = server.tuning.controls["dbar_C_m"]
    uuid = server.element_id(slider)
    origin = f"http://127.0.0.1:{server.port}"
    target = 0.37 if eng.params["dbar_C_m"] != 0.37 else 0.41

    async def go():
        async with Browser(server.port, origin) as b:
            box = await b.until(lambda m: m.get("type") == "GuiTextMessage" and m["props"].get("label") == "token")
            button = await b.until(lambda m: m.get("type") == "GuiButtonMessage" and m["props"].get("label") == "unlock")
            await b.send(vm.GuiUpdateMessage(box["uuid"], {"value": "wrong"}))
            await b.send(vm.GuiUpdateMessage(button["uuid"], {"value": True}))
            await b.until(lambda m: m.get("type") == "NotificationShowMessage" and "Wrong token" in json.dumps(m))
            await b.send(vm.GuiUpdateMessage(box["uuid"], {"value": TOKEN}))
            await b.send(vm.GuiUpdateMessage(button["uuid"], {"value": True}))
            await b.until(lambda m: m.get("type") == "NotificationShowMessage" and "Unlocked" in json.dumps(m))
            await b.send(vm.GuiUpdateMessage(uuid, {"value": target}))
            t0 = time.monotonic()
            while eng.params["dbar_C_m"] != target and time.monotonic() - t0 < 15:
                await asyncio.sleep(0.05)

    _in_thread(go)
    assert eng.params["dbar_C_m"] == target


# ---------------------------------------------------------------------------- the HTTP API
class ArmedDrives(FakeDrives):
    """What the API uses of a DriveStreamer (the UI tests' fake), armed by default."""

    def __init__(self, armed=True):
        super().__init__(())
        self.armed = armed


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    rec = tmp_path_factory.mktemp("recordings")
    eng = Engine(EngineConfig(rate_hz=200, realtime=False, scenario="walkby", source="sim:walkby"))
    drives = ArmedDrives(armed=False)
    srv = ApiServer(create_app(eng, rec, drives=drives, arm_token=TOKEN, allow_origins=("http://ops.example:9999",)),
                    "127.0.0.1", 0).start()
    yield {"engine": eng, "api": srv, "drives": drives, "rec": rec, "port": srv.port}
    srv.stop()


def _h(port, **extra):
    return {"Host": f"127.0.0.1:{port}", **extra}


def test_api_refuses_a_foreign_host_dns_rebinding(api):
    port = api["port"]
    for host in (f"rebound.example:{port}", "127.0.0.1:1", f"localhost.evil.example:{port}"):
        status, body = _raw_http(port, "GET", "/api/state", {"Host": host})
        assert 400 <= status < 500, host
        assert json.loads(body)["field"] == "host"
    status, _ = _raw_http(port, "GET", "/api/health", {"Host": f"localhost:{port}"})
    assert status == 200
    status, _ = _raw_http(port, "GET", "/api/health", {"Host": f"[::1]:{port}"})
    assert status == 200


def test_api_refuses_a_foreign_origin(api):
    port, eng = api["port"], api["engine"]
    before = eng.params["sigma_thre"]
    body = json.dumps({"sigma_thre": 0.2}).encode()
    for origin in ("http://evil.example", "null", f"http://evil.example:{port}"):
        status, data = _raw_http(port, "PATCH", "/api/params", _h(port, Origin=origin, **{"Content-Type": "application/json"}), body)
        assert status == 403 and json.loads(data)["field"] == "origin", origin
        status, _ = _raw_http(port, "GET", "/api/state", _h(port, Origin=origin))
        assert status == 403
    assert eng.params["sigma_thre"] == before
    for origin in (f"http://127.0.0.1:{port}", "http://ops.example:9999"):
        status, _ = _raw_http(port, "GET", "/api/state", _h(port, Origin=origin))
        assert status == 200, origin


def test_skeleton_needs_json(api):
    port, eng = api["port"], api["engine"]
    frame = json.dumps({"schema": "skel/1", "t": 0.0, "sensor": "kinect_v1", "units": "m", "frame": "robot",
                        "bodies": []}).encode()
    for ctype in ("text/plain", "application/x-www-form-urlencoded", None):
        headers = _h(port) if ctype is None else _h(port, **{"Content-Type": ctype})
        status, data = _raw_http(port, "POST", "/api/skeleton", headers, frame)
        assert status == 415, ctype
    status, _ = _raw_http(port, "POST", "/api/skeleton", _h(port, **{"Content-Type": "application/json; charset=utf-8"}), frame)
    assert status != 415


def test_body_bounds(api):
    port = api["port"]
    big = json.dumps({"action": "start", "name": "x" * (65 * 1024)}).encode()
    status, data = _raw_http(port, "POST", "/api/recordings", _h(port, **{"Content-Type": "application/json"}), big)
    assert status == 413 and json.loads(data)["field"] == "body"
    status, _ = _raw_http(port, "PATCH", "/api/params", _h(port, **{"Content-Type": "application/json"}),
                          json.dumps({"sigma_thre": 0.01, "pad": "y" * 70_000}).encode())
    assert status == 413
    # the skeleton has its own, larger bound: 200 kB is parsed (and refused as a frame), 2 MB is not read
    mid = b'{"schema": "skel/1", "pad": "' + b"z" * 200_000 + b'"}'
    status, _ = _raw_http(port, "POST", "/api/skeleton", _h(port, **{"Content-Type": "application/json"}), mid)
    assert status == 400
    huge = b'{"pad": "' + b"z" * 2_000_000 + b'"}'
    status, _ = _raw_http(port, "POST", "/api/skeleton", _h(port, **{"Content-Type": "application/json"}), huge)
    assert status == 413
    assert not list(api["rec"].glob("*.mcap"))


def test_chunked_body_is_bounded_too(api):
    port = api["port"]

    def chunks():
        yield b'{"action": "start", "name": "'
        for _ in range(100):
            yield b"a" * 1024
        yield b'"}'

    r = httpx.post(f"http://127.0.0.1:{port}/api/recordings", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413


def test_unknown_fields_are_refused(api):
    port, eng = api["port"], api["engine"]
    url = f"http://127.0.0.1:{port}"
    for path, body in (("/api/run", {"action": "pause", "junk": 1}), ("/api/recordings", {"action": "stop", "junk": "x"}),
                       ("/api/scenario", {"name": "reach", "junk": True}), ("/api/drives", {"action": "estop", "force": 1})):
        r = httpx.post(url + path, json=body)
        assert r.status_code == 422 and r.json()["field"] in ("junk", "force"), (path, r.text)
    r = httpx.patch(url + "/api/params", json={"sigma_thre": 0.02, "junk": 1})
    assert r.status_code == 422 and eng.params["sigma_thre"] != 0.02


def test_recording_names_with_control_characters(api):
    url = f"http://127.0.0.1:{api['port']}"
    for name in ("ab\n", "ab\r", "a\tb", "ab\x00", "ab\x7f"):
        r = httpx.post(url + "/api/recordings", json={"action": "start", "name": name})
        assert r.status_code == 422 and r.json()["field"] == "name", repr(name)
    assert not list(api["rec"].iterdir())


def test_step_is_bounded(api):
    url = f"http://127.0.0.1:{api['port']}"
    r = httpx.post(url + "/api/run", json={"action": "step", "steps": 10_001})
    assert r.status_code == 422 and r.json()["field"] == "steps"
    r = httpx.post(url + "/api/run", json={"action": "step", "steps": 1_000_000})
    assert r.status_code == 422
    spec = httpx.get(url + "/openapi.json").json()
    run = spec["components"]["schemas"]["RunBody"]["properties"]["steps"]
    maxima = [v for v in (run.get("maximum"), *(a.get("maximum") for a in run.get("anyOf", ()))) if v is not None]
    assert maxima == [10_000], run


def test_commands_that_would_move_armed_drives_are_refused(api):
    url = f"http://127.0.0.1:{api['port']}"
    eng, drives = api["engine"], api["drives"]
    drives.armed = True
    try:
        tick, scen = eng.k, eng.scenario_name
        task, ctrl = eng.params["task"], eng.params["controller"]
        other_task = "hold" if task != "hold" else "triangle"
        other_ctrl = "tj" if ctrl != "tj" else "vic"
        for path, body, method in (("/api/run", {"action": "reset"}, "POST"), ("/api/run", {"action": "step", "steps": 5}, "POST"),
                                   ("/api/scenario", {"name": "reach"}, "POST"), ("/api/params", {"task": other_task}, "PATCH"),
                                   ("/api/params", {"controller": other_ctrl}, "PATCH"),
                                   ("/api/params", {"controller": other_ctrl, "sigma_thre": 0.03}, "PATCH")):
            r = httpx.request(method, url + path, json=body)
            assert r.status_code == 409 and "disarm first" in r.json()["error"], (path, body, r.text)
        assert (eng.k, eng.scenario_name, eng.params["task"], eng.params["controller"]) == (tick, scen, task, ctrl)
        assert eng.params["sigma_thre"] != 0.03
        # what cannot move the arm hard stays open
        assert httpx.patch(url + "/api/params", json={"sigma_thre": 0.02}).status_code == 200
        assert httpx.patch(url + "/api/params", json={"task": task}).status_code == 200  # unchanged: not a switch
        assert httpx.post(url + "/api/run", json={"action": "pause"}).status_code == 200
    finally:
        drives.armed = False
    assert httpx.post(url + "/api/scenario", json={"name": "reach"}).status_code == 200


def test_arming_always_needs_the_token(api):
    url = f"http://127.0.0.1:{api['port']}"
    drives = api["drives"]
    drives.calls.clear()
    r = httpx.post(url + "/api/drives", json={"action": "arm"})
    assert r.status_code == 401 and drives.calls == []
    r = httpx.post(url + "/api/drives", json={"action": "arm"}, headers={"Authorization": "Bearer nope"})
    assert r.status_code == 401 and drives.calls == []
    assert httpx.post(url + "/api/drives", json={"action": "estop"}).status_code == 200  # stopping never waits
    r = httpx.post(url + "/api/drives", json={"action": "arm"}, headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200 and drives.calls == ["estop", "arm"]
    httpx.post(url + "/api/drives", json={"action": "disarm"})


def test_every_route_with_a_body_documents_it(api):
    spec = httpx.get(f"http://127.0.0.1:{api['port']}/openapi.json").json()
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            if method in ("post", "patch", "put"):
                assert "requestBody" in op and "application/json" in op["requestBody"]["content"], (method, path)


def test_serve_on_loopback_still_needs_the_token_to_arm(tmp_path):
    """``serve`` on loopback: changes are open to local scripts, arming is not; the API's guard is on."""
    import os
    import signal
    import socket
    import subprocess
    import sys

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    env = {**os.environ, "RISKSPACE_TOKEN": TOKEN}
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--no-ui", "--api-port", str(port), "--source", "sim:walkby",
                             "--recordings", str(tmp_path), "--allow-host", "robot.lan"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(url + "/api/health", timeout=1).json()["loop_alive"]:
                    break
            except (httpx.HTTPError, KeyError):
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                pytest.fail("serve did not come up")
            time.sleep(0.3)
        assert httpx.patch(url + "/api/params", json={"sigma_thre": 0.02}).status_code == 200  # loopback: open
        r = httpx.post(url + "/api/drives", json={"action": "arm"})
        assert r.status_code == 401 and r.json()["field"] == "token"
        r = httpx.post(url + "/api/drives", json={"action": "arm"}, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 409 and "--drives" in r.json()["error"]  # past the token: no drives configured
        status, _ = _raw_http(port, "GET", "/api/state", {"Host": f"rebound.example:{port}"})
        assert status == 421
        status, _ = _raw_http(port, "GET", "/api/state", {"Host": f"robot.lan:{port}"})  # --allow-host
        assert status == 200
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
        out = proc.stdout.read().decode(errors="replace")
        assert f"RISKSPACE_TOKEN={TOKEN}" in out
    finally:
        proc.kill()


# ---------------------------------------------------------------------------- in a real browser
class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


@pytest.fixture(scope="module")
def browser_ui(tmp_path_factory):
    """A loopback UI (changes open, arming needs the token) and its API, fake drives, Chromium."""
    from pathlib import Path
    import shutil

    from tests.test_ui import ARGS, CHROMIUM, FakeDrives

    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip(f"browser tests need Debian's Chromium at {CHROMIUM}")
    sync_api = pytest.importorskip("playwright.sync_api")
    from app.ui.app import UiServer

    eng = Engine(EngineConfig(rate_hz=200, realtime=True, scenario="exp2", source="sim:exp2"))
    eng.start()
    drives = FakeDrives(list(eng.robot.joint_names))
    clock = FakeClock()
    api = ApiServer(create_app(eng, tmp_path_factory.mktemp("rec"), drives=drives, arm_token=TOKEN), "127.0.0.1", 0).start()
    ui = UiServer(eng, host="127.0.0.1", port=0, token=TOKEN, drives=drives, api_url=api.url, clock=clock)
    pw = sync_api.sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium"),
                                 headless=True, args=ARGS)
    try:
        yield {"engine": eng, "ui": ui, "api": api, "drives": drives, "clock": clock, "browser": browser}
    finally:
        browser.close()
        pw.stop()
        ui.stop()
        api.stop()
        eng.stop()


def _foreign_site(html: str):
    """Serve ``html`` from another origin (another loopback port) — the attacker's page."""
    import http.server
    import threading

    class H(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            body = html.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


def test_a_page_on_another_origin_cannot_reach_the_ui_or_the_api(browser_ui):
    ui, api, eng = browser_ui["ui"], browser_ui["api"], browser_ui["engine"]
    scen = eng.scenario_name
    other = "reach" if scen != "reach" else "walkby"
    page_html = f"""<html><body><script>
      window.result = {{opened: false, closed: false}};
      const ws = new WebSocket("ws://127.0.0.1:{ui.port}", ["{SUBPROTOCOL}"]);
      ws.onopen = () => {{ window.result.opened = true; }};
      ws.onmessage = () => {{ window.result.message = true; }};
      ws.onclose = () => {{ window.result.closed = true; }};
      // a simple (no preflight) cross-site POST, as in the issue
      fetch("{api.url}/api/scenario", {{method: "POST", mode: "no-cors", headers: {{"Content-Type": "text/plain"}},
            body: JSON.stringify({{name: "{other}"}})}}).catch(() => null).then(() => {{ window.result.posted = true; }});
      fetch("{api.url}/api/skeleton", {{method: "POST", mode: "no-cors", headers: {{"Content-Type": "text/plain"}},
            body: "{{}}"}}).catch(() => null).then(() => {{ window.result.posted2 = true; }});
    </script></body></html>"""
    site = _foreign_site(page_html)
    rejects = eng.rejects.total
    try:
        page = browser_ui["browser"].new_page()
        page.goto(f"http://localhost:{site.server_address[1]}/")
        page.wait_for_function("window.result.closed && window.result.posted && window.result.posted2", timeout=20_000)
        res = page.evaluate("window.result")
        assert res["opened"] is False and "message" not in res
        page.close()
    finally:
        site.shutdown()
    assert eng.scenario_name == scen and eng.rejects.total == rejects  # nothing reached the engine


def _open_dialog(page, ui):
    from tests.test_ui import _tab

    _tab(page, "Drives")
    page.locator(f'[id="{ui.element_id(ui.drive_panel.toggle)}"]').dispatch_event("click")
    dialog = page.get_by_role("dialog")
    dialog.get_by_text("Stream to the drives?").wait_for(timeout=15_000)
    return dialog


def _new_page(browser_ui):
    ui = browser_ui["ui"]
    page = browser_ui["browser"].new_page(viewport={"width": 1600, "height": 1000})
    page.goto(f"http://127.0.0.1:{ui.port}/?fixedDpr=0.5")
    page.wait_for_selector("text=closest person", timeout=20_000)
    return page


def test_loopback_arming_is_one_click_with_the_offered_token(browser_ui):
    from tests.test_ui import _wait

    ui, drives = browser_ui["ui"], browser_ui["drives"]
    page = _new_page(browser_ui)
    try:
        dialog = _open_dialog(page, ui)
        token = dialog.locator("input").first
        assert token.input_value() == TOKEN  # offered: a same-origin browser on this computer
        assert drives.calls == []
        dialog.get_by_role("button", name="Arm and stream").dispatch_event("click")
        assert _wait(lambda: drives.calls == ["arm"]), drives.calls
        dialog.wait_for(state="detached", timeout=15_000)
        page.get_by_role("button", name="STOP").dispatch_event("click")
        assert _wait(lambda: "estop" in drives.calls), drives.calls
    finally:
        page.close()
        drives.calls.clear()


def test_a_wrong_token_arms_nothing(browser_ui):
    ui, drives = browser_ui["ui"], browser_ui["drives"]
    page = _new_page(browser_ui)
    try:
        dialog = _open_dialog(page, ui)
        token = dialog.locator("input").first
        token.fill("wrong", force=True)
        dialog.get_by_role("button", name="Arm and stream").dispatch_event("click")
        dialog.get_by_text("wrong token").wait_for(timeout=15_000)
        assert drives.calls == [] and not drives.armed
    finally:
        page.close()


def test_the_confirmation_expires_after_30_s(browser_ui):
    from tests.test_ui import _wait

    ui, drives, clock = browser_ui["ui"], browser_ui["drives"], browser_ui["clock"]
    page = _new_page(browser_ui)
    try:
        dialog = _open_dialog(page, ui)
        assert len([c for c in ui.drive_panel.confirmations.values() if c is not None]) == 1
        clock.t += 29.0
        ui.drive_panel.expire()
        assert len(ui.drive_panel.confirmations) == 1  # not yet
        clock.t += 2.0
        ui.drive_panel.expire()
        assert ui.drive_panel.confirmations == {}
        dialog.wait_for(state="detached", timeout=15_000)
        assert drives.calls == []
        # a stale Arm press (a dialog opened 31 s ago, clicked now) arms nothing either
        dialog = _open_dialog(page, ui)
        clock.t += 31.0
        dialog.get_by_role("button", name="Arm and stream").dispatch_event("click")
        assert _wait(lambda: ui.drive_panel.confirmations == {})
        assert drives.calls == []
    finally:
        page.close()


def test_the_confirmation_goes_with_its_browser(browser_ui):
    """An attacker's (or anyone's) open dialog never blocks arming from another browser, and it is
    dropped when its browser disconnects."""
    from tests.test_ui import _wait

    ui, drives = browser_ui["ui"], browser_ui["drives"]
    first, second = _new_page(browser_ui), _new_page(browser_ui)
    try:
        _open_dialog(first, ui)
        (cid_first,) = [cid for cid, c in ui.drive_panel.confirmations.items() if c is not None]
        dialog = _open_dialog(second, ui)  # its own dialog, while the first is open
        assert len(ui.drive_panel.confirmations) == 2
        first.close()
        assert _wait(lambda: cid_first not in ui.drive_panel.confirmations, 15.0)
        dialog.get_by_role("button", name="Arm and stream").dispatch_event("click")
        assert _wait(lambda: drives.calls == ["arm"]), drives.calls
        second.get_by_role("button", name="STOP").dispatch_event("click")
        assert _wait(lambda: not drives.armed)
    finally:
        for p in (first, second):
            if not p.is_closed():
                p.close()
        drives.calls.clear()


def test_run_controls_refuse_while_armed(browser_ui):
    from tests.test_ui import _tab, _wait

    ui, eng, drives = browser_ui["ui"], browser_ui["engine"], browser_ui["drives"]
    page = _new_page(browser_ui)
    drives.armed = True
    try:
        ui.monitor.refresh()
        tick0 = eng.snapshot().get("tick")
        _tab(page, "Run")
        page.get_by_role("button", name="reset").dispatch_event("click")
        page.get_by_text("reset: the drives are armed — disarm first").first.wait_for(timeout=15_000)
        _tab(page, "Tune")
        ctrl = ui.tuning.controls["controller"]
        before = eng.params["controller"]
        ui.tuning.change({"controller": "tj" if before != "tj" else "vic"}, client=None, event=type("E", (), {"client_id": 0})())
        assert _wait(lambda: "disarm first" in page.inner_text("body"))
        assert eng.params["controller"] == before and ctrl.value == before
        assert eng.snapshot().get("tick") >= tick0  # the run went on: no reset
    finally:
        drives.armed = False
        ui.monitor.refresh()
        page.close()


def test_token_is_offered_only_to_a_browser_on_this_computer(browser_ui, monkeypatch):
    from app.ui import guard

    ui = browser_ui["ui"]
    client = type("C", (), {"client_id": 99})()
    own = f"http://127.0.0.1:{ui.port}"
    for info, offered in (({"address": "127.0.0.1", "origin": own}, True),
                          ({"address": "::1", "origin": f"http://localhost:{ui.port}"}, True),
                          ({"address": "192.168.1.7", "origin": own}, False),  # another computer
                          ({"address": "127.0.0.1", "origin": None}, False),  # not a page
                          ({"address": "127.0.0.1", "origin": "http://ops.example:9999"}, False),
                          ({"address": "127.0.0.1", "origin": "http://127.0.0.1:1"}, False),
                          ({}, False)):
        monkeypatch.setattr(guard, "peer", lambda server, cid, info=info: info)
        assert (ui._offer_token(client) == TOKEN) is offered, info
        assert offered or ui._offer_token(client) == ""


def test_a_browser_that_never_sent_a_camera_message_changes_nothing(browser_ui):
    """viser runs no callbacks for such a client but would store and broadcast its values (the
    operator's next edit then applied them). On loopback, where changes need no token, its
    updates are dropped too; the same browser, once it sent its camera, is heard."""
    eng, server = browser_ui["engine"], browser_ui["ui"]
    slider = server.tuning.controls["dbar_J_deg"]
    uuid = server.element_id(slider)
    before = slider.value
    target = 20.0 if before != 20.0 else 25.0
    origin = f"http://127.0.0.1:{server.port}"
    known = set(server.server.get_clients())

    async def go():
        b = Browser(server.port, origin)
        b.ws = await _ws_open(server.port, origin)
        try:
            await b.until(lambda m: m.get("type") == "GuiSliderMessage" and m.get("uuid") == uuid)
            await b.send(vm.GuiUpdateMessage(uuid, {"value": target}))
            await b.drain()
            assert slider.value == before and eng.params["dbar_J_deg"] == before
            await b.send(CAMERA)
            t0 = time.monotonic()
            while not set(server.server.get_clients()) - known and time.monotonic() - t0 < 10:
                await asyncio.sleep(0.05)
            await b.send(vm.GuiUpdateMessage(uuid, {"value": target}))
            t0 = time.monotonic()
            while eng.params["dbar_J_deg"] != target and time.monotonic() - t0 < 15:
                await asyncio.sleep(0.05)
        finally:
            await b.ws.close()

    _in_thread(go)
    assert eng.params["dbar_J_deg"] == target


def test_the_ui_refuses_to_start_unguarded(monkeypatch):
    """If viser stopped going through the guard (an upgrade), the UI does not start open."""
    from viser.infra import _infra

    from app.ui import guard
    from app.ui.app import UiServer

    eng = Engine(EngineConfig(rate_hz=200, realtime=False, scenario="walkby", source="sim:walkby"))
    with pytest.raises(RuntimeError, match="unguarded"):
        monkeypatch.setattr(_infra, "websockets", websockets)  # viser's own, unguarded
        UiServer(eng, host="127.0.0.1", port=0)
    monkeypatch.setattr(guard, "check_installed", lambda: None)  # only the live probe left
    with pytest.raises(RuntimeError, match="did not answer"):
        UiServer(eng, host="127.0.0.1", port=0)


def test_ui_messages_are_bounded(ui):
    port = ui["ui"].port

    async def go():
        ws = await _ws_open(port, f"http://127.0.0.1:{port}")
        await ws.send(b"\x00" * (2 << 20))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as e:
            async with asyncio.timeout(10):
                while True:
                    await ws.recv()
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big

    _in_thread(go)


def test_origin_policy_rules():
    from app.api.security import OriginPolicy

    p = OriginPolicy("127.0.0.1")
    ok = [("127.0.0.1:8000", None), ("localhost:8000", None), ("[::1]:8000", None), ("LOCALHOST:8000", "http://localhost:8000/"),
          ("127.0.0.1:8000", "http://127.0.0.1:8000")]
    for host, origin in ok:
        assert p.check(host, origin, 8000, "127.0.0.1") is None, (host, origin)
    bad = [(None, None, 400), ("evil.example:8000", None, 421), ("127.0.0.1", None, 421), ("127.0.0.1:80", None, 421),
           ("127.0.0.1:8000@evil", None, 421), ("::1:8000", None, 421), ("127.0.0.1:8000", "http://evil.example", 403),
           ("127.0.0.1:8000", "null", 403), ("127.0.0.1:8000", "https://127.0.0.1:8000", 403),
           ("127.0.0.1:8000", "http://127.0.0.1:8001", 403)]
    for host, origin, status in bad:
        assert p.check(host, origin, 8000, "127.0.0.1")[0] == status, (host, origin)
    # a wildcard bind: the interface the request came in on, and the literal bound address
    w = OriginPolicy("0.0.0.0")
    assert w.check("192.168.1.5:8080", "http://192.168.1.5:8080", 8080, "192.168.1.5") is None
    assert w.check("0.0.0.0:8080", None, 8080, "127.0.0.1") is None
    assert w.check("robot.lan:8080", None, 8080, "192.168.1.5")[0] == 421
    assert OriginPolicy("::").check("[::]:8000", None, 8000, "::1") is None
    # --allow-host NAME (server's port) or NAME:PORT (exactly); --allow-origin URL
    a = OriginPolicy("127.0.0.1", allow_origins=["https://ops.example/"], allow_hosts=["robot.lan", "localhost:9090"])
    assert a.check("robot.lan:8080", "http://robot.lan:8080", 8080, "127.0.0.1") is None
    assert a.check("robot.lan:8081", None, 8080, "127.0.0.1")[0] == 421
    assert a.check("localhost:9090", "http://localhost:9090", 8080, "127.0.0.1") is None  # an ssh tunnel on another port
    assert a.check("robot.lan:8080", "https://ops.example", 8080, "127.0.0.1") is None
    with pytest.raises(ValueError):
        OriginPolicy("127.0.0.1", allow_hosts=["http://robot.lan/"])
