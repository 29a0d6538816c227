"""The HTTP API over real loopback HTTP, driven by the Python client."""

import json
import socket

import httpx
import pytest

from app.api.client import ApiClientError, Client
from app.api.server import ApiServer, create_app
from app.runtime.engine import Engine, EngineConfig
from app.sim.human import human_joints


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    rec_dir = tmp_path_factory.mktemp("recordings")
    eng = Engine(EngineConfig(rate_hz=500, realtime=True, scenario="exp2", source="sim:exp2"))
    eng.start()
    api = ApiServer(create_app(eng, rec_dir), "127.0.0.1", 0).start()
    yield eng, api, rec_dir
    api.stop()
    eng.stop()


@pytest.fixture()
def client(server):
    with Client(server[1].url) as c:
        yield c


def _valid_frame(t=0.0):
    return {"schema": "skel/1", "t": t, "sensor": "kinect_v1", "units": "m", "frame": "robot",
            "bodies": [{"id": 7, "joints": [[*p, 2] for p in human_joints([1.5, 0, 0]).tolist()]}]}


def test_health_state_openapi(server, client):
    h = client.health()
    assert h["status"] == "ok" and h["loop_alive"]
    st = client.state()
    for key in ("region", "t_s", "q", "loop", "skeleton", "recording", "params"):
        assert key in st
    spec = httpx.get(server[1].url + "/openapi.json").json()
    assert "/api/params" in spec["paths"] and "/api/drives" in spec["paths"]


def test_params_roundtrip_and_errors(client):
    p = client.params()
    assert p["values"]["sigma_thre"] == 0.01 and p["specs"]["k_r"]["min"] > 0
    assert client.set_params(sigma_thre=0.03)["sigma_thre"] == 0.03
    assert client.params()["values"]["sigma_thre"] == 0.03
    with pytest.raises(ApiClientError) as e:
        client.set_params(sigma_thre=0.04, k_r=-5)
    assert e.value.status == 422 and e.value.field == "k_r"
    assert client.params()["values"]["sigma_thre"] == 0.03  # unchanged
    with pytest.raises(ApiClientError) as e:
        client.set_params(phi="quartic")
    assert "paper, cubic" in str(e.value)
    r = httpx.patch(client._http.base_url.join("/api/params"), content=b"{not json")
    assert r.status_code == 400 and r.json()["field"] == "body"


def test_scenarios_and_run(client, server):
    sc = client.scenarios()
    names = {s["name"] for s in sc["scenarios"]}
    assert {"exp1", "exp2", "walkby", "reach", "two_people"} <= names
    assert client.scenario("walkby")["scenario"] == "walkby"
    with pytest.raises(ApiClientError) as e:
        client.scenario("moonwalk")
    assert e.value.status == 422 and e.value.field == "name"
    client.run("pause")
    t0 = client.state()["tick"]
    client.run("step", 50)
    assert client.state()["tick"] == t0 + 50
    with pytest.raises(ApiClientError) as e:
        client.run("fly")
    assert e.value.status == 422 and e.value.field == "action"
    with pytest.raises(ApiClientError) as e:
        client.run("step", 0)
    assert e.value.field == "steps"
    client.run("start")


@pytest.mark.realtime
def test_skeleton_post_valid_and_malformed(client, server):
    eng = server[0]
    before = eng.rejects.total
    assert client.skeleton(_valid_frame())["accepted"]
    bad = [b"{", json.dumps({**_valid_frame(), "schema": "skel/2"}), json.dumps({**_valid_frame(), "sensor": "leap"}),
           json.dumps(_valid_frame()).replace("2]", "NaN]", 1), json.dumps({**_valid_frame(), "bodies": [{"id": 1, "joints": [[0, 0, 0, 2]]}]})]
    for body in bad:
        with pytest.raises(ApiClientError) as e:
            client.skeleton(body.encode() if isinstance(body, str) else body)
        assert e.value.status == 400 and e.value.field
    assert eng.rejects.total == before + len(bad)
    import time

    time.sleep(0.1)  # the state is a ~30 Hz snapshot
    assert client.state()["skeleton"]["rejected"]["rejected"] >= len(bad)
    assert client.health()["loop_alive"]  # never fatal


def test_skeleton_post_counts_accepted_and_refuses_stale_stamps(client, server):
    """Issue 9: frames posted to the API are counted as accepted, and a t that does not increase
    (per sensor) is refused and counted, as on every other source."""
    eng = server[0]
    acc0, dup0 = eng.rejects.accepted, eng.rejects.count("duplicate_t") + eng.rejects.count("out_of_order")
    client.skeleton(_valid_frame(t=500.0))
    client.skeleton(_valid_frame(t=500.5))
    for t in (500.5, 499.0):
        with pytest.raises(ApiClientError) as e:
            client.skeleton(_valid_frame(t=t))
        assert e.value.status == 400 and e.value.field in ("duplicate_t", "out_of_order")
    assert eng.rejects.accepted == acc0 + 2
    assert eng.rejects.count("duplicate_t") + eng.rejects.count("out_of_order") == dup0 + 2


@pytest.mark.realtime
def test_recordings_and_replay(client, server, tmp_path):
    from app.runtime.replay import replay

    with pytest.raises(ApiClientError) as e:
        client.start_recording("../escape")
    assert e.value.status == 422 and e.value.field == "name"
    with pytest.raises(ApiClientError):
        client.start_recording("/etc/passwd")
    client.scenario("reach")
    client.start_recording("api-run")
    import time

    time.sleep(1.0)
    st = client.stop_recording()
    assert st["messages"] > 10 and not st["error"]
    listing = client.recordings()
    assert any(r["name"] == "api-run.mcap" for r in listing["recordings"])
    res = replay(server[2] / "api-run.mcap")
    assert res.identical and res.states_compared > 20  # a live, threaded run replays bit for bit


def test_report_and_drives(client):
    rep = client.report()
    assert rep["ticks"] > 0 and "time_in_region_s" in rep
    assert client.drives()["configured"] is False
    with pytest.raises(ApiClientError) as e:
        client.drives_action("arm")
    assert e.value.status == 409 and "--drives" in str(e.value)
    assert client.drives_action("estop")["armed"] is False


@pytest.mark.realtime
def test_token_required_beyond_loopback(tmp_path):
    eng = Engine(EngineConfig(rate_hz=200, realtime=False, scenario="walkby", source="sim:walkby"))
    api = ApiServer(create_app(eng, tmp_path, token="s3cret"), "127.0.0.1", 0).start()
    try:
        with Client(api.url) as anon:
            assert anon.state()["tick"] >= 0  # reads are open
            with pytest.raises(ApiClientError) as e:
                anon.set_params(k_r=200)
            assert e.value.status == 401
        with Client(api.url, token="s3cret") as c:
            assert c.set_params(k_r=200)["k_r"] == 200
    finally:
        api.stop()


@pytest.mark.realtime
def test_busy_port_is_reported():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    port = s.getsockname()[1]
    from app.errors import RiskspaceError

    eng = Engine(EngineConfig(rate_hz=200, realtime=False, scenario="walkby", source="sim:walkby"))
    try:
        with pytest.raises(RiskspaceError, match="could not start"):
            ApiServer(create_app(eng, "/tmp"), "127.0.0.1", port).start()
    finally:
        s.close()


@pytest.mark.realtime
def test_engine_in_its_own_process_behind_the_api(tmp_path):
    from app.runtime.process import EngineProcess

    eng = EngineProcess(EngineConfig(rate_hz=500, realtime=True, scenario="reach", source="sim:reach"))
    api = ApiServer(create_app(eng, tmp_path), "127.0.0.1", 0).start()
    try:
        import time

        time.sleep(0.8)
        with Client(api.url) as c:
            st = c.state()
            assert st["loop"]["process"] == "own process" and st["tick"] > 100
            assert c.set_params(dbar_C_m=0.3)["dbar_C_m"] == 0.3
            with pytest.raises(ApiClientError) as e:  # errors cross the process boundary intact
                c.set_params(dbar_C_m=9)
            assert e.value.status == 422 and e.value.field == "dbar_C_m"
            with pytest.raises(ApiClientError):
                c.skeleton(b"garbage")
            c.start_recording("proc")
            time.sleep(0.5)
            assert c.stop_recording()["messages"] > 5
            rs = eng.robot_state()
            assert rs["tick"] > 0 and rs["q"].shape == (6,)
    finally:
        api.stop()
        eng.stop()
    from app.runtime.replay import replay

    assert replay(tmp_path / "proc.mcap").identical


@pytest.mark.realtime
def test_serve_command_starts_and_stops_cleanly(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--no-ui", "--api-port", str(port), "--source", "sim:walkby",
                             "--recordings", str(tmp_path)], cwd=os.getcwd(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 90
        while time.time() < deadline:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).json()["loop_alive"]:
                    break
            except (httpx.HTTPError, KeyError):
                time.sleep(0.3)
        else:
            pytest.fail("serve did not come up: " + proc.stdout.read1().decode(errors="replace"))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        proc.kill()


def test_connections_send_without_nagle_delay(server):
    """Every accepted connection has TCP_NODELAY: uvicorn writes a response's head and body
    separately, and with Nagle on a keep-alive client waited out its delayed ACK (~40 ms) for
    every body after the first (measured: 44 ms per GET /api/state with httpx, 2 ms with curl).
    asyncio sets TCP_NODELAY only on sockets whose proto is IPPROTO_TCP, so the API's own
    listening socket must be created with it."""
    api = server[1]
    with socket.create_connection((api.host, api.port)) as s:
        for _ in range(2):  # keep-alive: the second answer is the one Nagle used to hold back
            s.sendall(f"GET /api/health HTTP/1.1\r\nHost: {api.host}:{api.port}\r\n\r\n".encode())
            buf = b""
            while b"\r\n\r\n" not in buf:
                buf += s.recv(65536)
        conns = list(api._server.server_state.connections)
        socks = [c.transport.get_extra_info("socket") for c in conns if getattr(c, "transport", None) is not None]
        assert socks, "no accepted connection found"
        assert all(sk.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) for sk in socks)
