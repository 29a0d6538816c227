"""serve --foxglove-port (app.foxglove.live): a real websocket client speaks the Foxglove protocol
to the relay on an ephemeral port — serverInfo, advertise, subscribe, binary messageData — and
decodes /scene with the schema the server advertised; foreign Origins and Hosts are refused before
the handshake, and the SDK's own port accepts no client that trusts the usual certificate store."""

from __future__ import annotations

import base64
import json
import ssl
import struct

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from app.foxglove.live import SUBPROTOCOL, FoxgloveLive
from app.runtime.engine import Engine, EngineConfig

pytest.importorskip("mcap_protobuf")
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

pytestmark = pytest.mark.realtime


@pytest.fixture(scope="module")
def live():
    eng = Engine(EngineConfig(realtime=False, scenario="exp2", source="sim:exp2"))
    eng.run_ticks(1500)  # the person is inside the buffer: risk lines to draw
    fox = FoxgloveLive(eng, port=0, allow_origins=("https://app.foxglove.dev",)).start()
    yield fox, eng
    fox.stop()


def _handshake(ws):
    info = json.loads(ws.recv(timeout=10))
    assert info["op"] == "serverInfo" and info["capabilities"] == []  # read-only: no parameters, services, publishing
    adv = json.loads(ws.recv(timeout=10))
    assert adv["op"] == "advertise"
    return {c["topic"]: c for c in adv["channels"]}


def _upgrade_status(port, host, origin=None) -> int:
    """A raw upgrade request with exactly this Host (websockets' client always adds its own)."""
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.putrequest("GET", "/", skip_host=True)
        headers = {"Host": host, "Upgrade": "websocket", "Connection": "Upgrade", "Sec-WebSocket-Version": "13",
                   "Sec-WebSocket-Key": base64.b64encode(b"0123456789abcdef").decode(), "Sec-WebSocket-Protocol": SUBPROTOCOL}
        if origin is not None:
            headers["Origin"] = origin
        for k, v in headers.items():
            conn.putheader(k, v)
        conn.endheaders()
        return conn.getresponse().status
    finally:
        conn.close()


def _first_message(ws, sub_id):
    while True:
        frame = ws.recv(timeout=10)
        if isinstance(frame, bytes) and frame[0] == 0x01:  # messageData
            sid, stamp_ns = struct.unpack_from("<IQ", frame, 1)
            if sid == sub_id:
                return stamp_ns, frame[13:]


def test_client_subscribes_and_decodes_a_scene_with_the_advertised_schema(live):
    fox, eng = live
    with connect(f"ws://127.0.0.1:{fox.port}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        chans = _handshake(ws)
        assert set(chans) == {"/tf", "/scene", "/joint_states", "/risk"}
        scene_ch, risk_ch = chans["/scene"], chans["/risk"]
        assert (scene_ch["schemaName"], scene_ch["encoding"]) == ("foxglove.SceneUpdate", "protobuf")
        assert risk_ch["schemaEncoding"] == "jsonschema" and json.loads(risk_ch["schema"])["title"] == "riskspace.Risk"
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 11, "channelId": scene_ch["id"]},
                                                                 {"id": 12, "channelId": risk_ch["id"]}]}))
        _, payload = _first_message(ws, 11)
        schema = Schema(id=1, name=scene_ch["schemaName"], encoding="protobuf", data=base64.b64decode(scene_ch["schema"]))
        scene = DecoderFactory().decoder_for("protobuf", schema)(payload)
        ent = {e.id: e for e in scene.entities}
        assert set(ent) == {"robot", "human", "risk_lines", "target"}
        a, b = eng.robot.capsules_world(eng.robot.kinematics(np.array(eng.snapshot()["q"]), np.zeros(eng.robot.n)))
        assert len(ent["robot"].cylinders) == int(np.sum(np.linalg.norm(b - a, axis=1) > 1e-9))
        assert len(ent["human"].cylinders) > 10  # a whole person
        snap = eng.snapshot()
        assert len(ent["risk_lines"].lines[0].points) == 2 * sum(1 for p in snap["active"] if p["x_robot"] is not None)
        _, risk = _first_message(ws, 12)
        risk = json.loads(risk)
        assert risk["tick"] == snap["tick"] and risk["r_plus_norm"] == snap["r_plus_norm"]
    assert fox.published > 0


def test_foreign_origin_and_host_are_refused_before_the_handshake(live):
    fox, _ = live
    url = f"ws://127.0.0.1:{fox.port}"
    with pytest.raises(InvalidStatus) as e:
        connect(url, subprotocols=[SUBPROTOCOL], additional_headers={"Origin": "http://evil.example"}, open_timeout=10)
    assert e.value.response.status_code == 403
    assert _upgrade_status(fox.port, f"rebound.example:{fox.port}") == 421  # DNS rebinding: a name that is not this server
    assert _upgrade_status(fox.port, f"127.0.0.1:{fox.port}", "null") == 403
    assert _upgrade_status(fox.port, f"127.0.0.1:{fox.port}") == 101  # the same raw request, own Host: served
    for origin in (f"http://127.0.0.1:{fox.port}", "https://app.foxglove.dev"):  # its own, and --allow-origin's
        with connect(url, subprotocols=[SUBPROTOCOL], additional_headers={"Origin": origin}, open_timeout=10) as ws:
            assert _handshake(ws)


def test_the_sdk_port_takes_no_client_that_trusts_the_usual_certificates(live):
    """What a web page (or any client without the start-up certificate) gets on the SDK's port."""
    fox, _ = live
    with pytest.raises(ssl.SSLCertVerificationError):
        connect(fox._upstream, subprotocols=[SUBPROTOCOL], ssl=ssl.create_default_context(), open_timeout=10)


def test_a_client_without_the_subprotocol_is_turned_away(live):
    fox, _ = live
    with pytest.raises(InvalidStatus) as e:
        connect(f"ws://127.0.0.1:{fox.port}", open_timeout=10)
    assert e.value.response.status_code == 400


def test_a_taken_port_is_a_clear_error_and_serve_takes_the_option(live):
    from app.cli import build_parser
    from app.errors import RiskspaceError

    fox, eng = live
    with pytest.raises(RiskspaceError, match=f"cannot serve Foxglove on 127.0.0.1:{fox.port}"):
        FoxgloveLive(eng, port=fox.port).start()
    assert build_parser().parse_args(["serve", "--foxglove-port", "8765"]).foxglove_port == 8765
    assert build_parser().parse_args(["serve"]).foxglove_port is None  # off unless asked for
