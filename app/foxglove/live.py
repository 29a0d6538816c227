"""``serve --foxglove-port P``: the recording's Foxglove channels, live, over the Foxglove
WebSocket protocol (subprotocol ``foxglove.sdk.v1``), with the server's Origin/Host rules.

    engine.snapshot() ──(30 Hz, this process)──▶ FoxgloveScene ──▶ foxglove-sdk server
        (wss on 127.0.0.1:<ephemeral>, self-signed) ◀──relay── guard on --host:P ◀── Foxglove

* The channels are app.runtime.foxglove_scene's: ``/tf``, ``/scene``, ``/joint_states``
  (``foxglove.*`` protobuf) and ``/risk`` (JSON, its JSON schema), drawn from the newest snapshot
  at ``SCENE_HZ`` while at least one client is subscribed (nothing is computed otherwise). Time
  stamps are wall-clock (``clock``, injectable), as Foxglove expects of a live source.
* foxglove-sdk 0.30's server checks neither Origin nor Host (it takes any page's WebSocket), so it
  is never the one the user connects to: it listens on an ephemeral loopback port with TLS and a
  certificate made at start-up (no browser trusts it, so no web page can reach that port even if
  it finds it), and a relay on ``--host:P`` (127.0.0.1 by default) checks each upgrade with
  :class:`~app.api.security.OriginPolicy` exactly as the UI does (app.ui.guard.verdict: 403 for a
  foreign Origin, 421 for a foreign Host, before any Foxglove message) and then relays frames both
  ways. The Foxglove web app's Origin is foreign like any other: ``serve --allow-origin
  https://app.foxglove.dev`` allows it; the desktop app and scripts that send no Origin are let in.
* Read-only: the server advertises no capability (no parameters, services or client
  publishing), so nothing that comes in over this port can change the engine or move the arm.
"""

from __future__ import annotations

import datetime
import ipaddress
import ssl
import threading
import time

import foxglove
from foxglove.channels import (
    FrameTransformsChannel,
    JointStatesChannel,
    SceneUpdateChannel,
)
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.sync.server import serve

from app.api.security import OriginPolicy
from app.errors import RiskspaceError
from app.runtime.foxglove_scene import RISK_SCHEMA_BYTES, SCENE_HZ, FoxgloveScene

SUBPROTOCOL = "foxglove.sdk.v1"
MAX_CLIENT_MESSAGE_BYTES = 1 << 16  # clients only subscribe/unsubscribe: small JSON


def self_signed_pair() -> tuple[bytes, bytes]:
    """(certificate, PKCS#8 key) in PEM for 127.0.0.1, valid a year, made fresh per start."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "riskspace foxglove (internal)")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=365))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    return (cert.public_bytes(serialization.Encoding.PEM),
            key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))


class _Subscriptions:
    """foxglove-sdk ServerListener: counts subscriptions, so the scene is drawn only when watched."""

    def __init__(self):
        self.count = 0
        self._lock = threading.Lock()

    def on_subscribe(self, client, channel):
        with self._lock:
            self.count += 1

    def on_unsubscribe(self, client, channel):
        with self._lock:
            self.count = max(0, self.count - 1)


class FoxgloveLive:
    """Start with :meth:`start`, stop with :meth:`stop`; ``port`` is the relay's (the user's) port."""

    def __init__(self, engine, port: int = 8765, host: str = "127.0.0.1", allow_origins=(), allow_hosts=(),
                 robot=None, clock=time.time_ns):
        self.engine = engine
        self.host = host
        self._want_port = int(port)
        self.policy = OriginPolicy(host, allow_origins, allow_hosts)
        self._clock = clock
        self._scene = FoxgloveScene(robot or getattr(engine, "robot", None) or _robot())
        self._stop = threading.Event()
        self._subs = _Subscriptions()
        self.published = 0  # snapshots sent (tests, status)
        self.port: int | None = None

    # ------------------------------------------------------------------ life cycle
    def start(self) -> FoxgloveLive:
        cert, key = self_signed_pair()
        self._ssl = ssl.create_default_context(cadata=cert.decode())  # trusts that certificate only
        self.ctx = foxglove.Context()
        self._channels = {
            "/tf": FrameTransformsChannel("/tf", context=self.ctx),
            "/scene": SceneUpdateChannel("/scene", context=self.ctx),
            "/joint_states": JointStatesChannel("/joint_states", context=self.ctx),
            "/risk": foxglove.Channel("/risk", schema=foxglove.Schema(name="riskspace.Risk", encoding="jsonschema",
                                                                      data=RISK_SCHEMA_BYTES),
                                      message_encoding="json", context=self.ctx),
        }
        self._sdk = foxglove.start_server(name="riskspace", host="127.0.0.1", port=0, context=self.ctx,
                                          server_listener=self._subs, tls_cert=cert, tls_key=key)
        self._upstream = f"wss://127.0.0.1:{self._sdk.port}"
        try:
            self._relay = serve(self._relay_one, self.host, self._want_port, process_request=self._guard,
                                subprotocols=[SUBPROTOCOL], max_size=MAX_CLIENT_MESSAGE_BYTES)
        except OSError as exc:
            self._sdk.stop()
            raise RiskspaceError(f"cannot serve Foxglove on {self.host}:{self._want_port}: {exc.strerror or exc}") from exc
        self.port = self._relay.socket.getsockname()[1]
        self._threads = [threading.Thread(target=self._relay.serve_forever, name="foxglove-relay", daemon=True),
                         threading.Thread(target=self._publish_loop, name="foxglove-publish", daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._relay.shutdown()
        self._sdk.stop()
        for t in self._threads:
            t.join(2.0)

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "", "::", "[::]") else self.host
        return f"ws://{host}:{self.port}"

    # ------------------------------------------------------------------ the guarded relay
    def _guard(self, connection, request):
        """OriginPolicy before the handshake, as app.ui.guard does for the UI (403 / 421 / 400)."""
        local = connection.local_address
        hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
        if len(hosts) > 1 or len(origins) > 1:
            return connection.respond(400, "one Host and at most one Origin header\n")
        why = self.policy.check(hosts[0] if hosts else None, origins[0] if origins else None, int(local[1]), local[0])
        return None if why is None else connection.respond(why[0], why[1] + "\n")

    def _relay_one(self, client):
        if client.subprotocol != SUBPROTOCOL:
            client.close(1002, f"this server speaks {SUBPROTOCOL}")
            return
        try:
            upstream = connect(self._upstream, subprotocols=[SUBPROTOCOL], ssl=self._ssl, max_size=None, open_timeout=15)
        except (OSError, TimeoutError) as exc:
            client.close(1011, f"Foxglove server unavailable: {exc}"[:120])
            return
        with upstream:
            back = threading.Thread(target=_pump, args=(client, upstream), name="foxglove-relay-in", daemon=True)
            back.start()
            _pump(upstream, client)
            back.join(2.0)

    # ------------------------------------------------------------------ publishing
    def _publish_loop(self):
        period = 1.0 / SCENE_HZ
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t = max(next_t + period, time.monotonic() - period)  # SCENE_HZ on average, no burst after a stall
            if self._subs.count == 0:
                continue
            try:
                snap = self.engine.snapshot()
                if not snap or "q" not in snap:
                    continue
                now = int(self._clock())
                for topic, msg in self._scene.messages(snap, now):
                    self._channels[topic].log(msg, log_time=now)
                self.published += 1
            except Exception:  # noqa: BLE001 - a drawing glitch must not end the live view
                time.sleep(period)


def _pump(src, dst):
    """Frames from ``src`` to ``dst`` until either side closes; then close both."""
    try:
        for message in src:
            dst.send(message)
    except ConnectionClosed:
        pass
    finally:
        src.close()
        dst.close()


def _robot():
    from app.robot.model import RobotModel

    return RobotModel()
