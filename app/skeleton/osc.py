"""The OSC source, in the KinectV2-OSC layout (microcosm/KinectV2-OSC, ``MessageBuilder.cs``).

One OSC message per joint and per frame, address ``/bodies/{bodyId}/joints/{JointType}`` with
``bodyId`` the SDK's 64-bit ``Body.TrackingId`` in decimal and ``JointType`` the Kinect v2 enum
name (``SpineBase`` ... ``ThumbRight``, see :data:`app.skeleton.joints.KINECT_V2_JOINTS`),
arguments ``x, y, z`` (float, camera space, metres) and ``trackingState`` (string ``Tracked`` /
``Inferred`` / ``NotTracked``); plus ``/bodies/{bodyId}/hands/{Left|Right}`` with ``handState,
handConfidence`` strings, which are accepted and ignored. Messages are sent one by one (no
bundle; bundles are accepted too), only for tracked bodies, 25 joints then the two hands; the
app sends no timestamp and by default broadcasts to 127.0.0.1:12345. The first releases sent
``x, y, z`` only: three arguments are accepted as ``Tracked``. Assembled frames go through the
bounded intake (:mod:`app.skeleton.intake`).
"""

from __future__ import annotations

import logging
import math
import socket
import time

import numpy as np

from app.errors import ParamError
from app.skeleton.format import MAX_BODIES, FrameError, RejectCounter, parse_frame
from app.skeleton.frame import INFERRED, NOT_TRACKED, SCHEMA, TRACKED, UNITS
from app.skeleton.intake import COST_BYTES, DEFAULT_MAX_RATE_HZ, Intake, _allow_list, _Buckets
from app.skeleton.joints import SENSOR_MAPS
from app.skeleton.source_base import _ThreadedSource
from app.skeleton.udp import UDP_BUFFER_BYTES, _check_port

log = logging.getLogger(__name__)

OSC_STATES = {"Tracked": TRACKED, "Inferred": INFERRED, "NotTracked": NOT_TRACKED}
DEFAULT_OSC_DATAGRAM_HZ = 20000.0  # OSC: one message per joint, 6 bodies x 27 x 30 Hz ~ 4900/s
DEFAULT_OSC_TOTAL_HZ = 40000.0


def _osc_server_class():
    from pythonosc.osc_packet import OscPacket, ParseError
    from pythonosc.osc_server import BlockingOSCUDPServer

    class _Server(BlockingOSCUDPServer):
        max_packet_size = UDP_BUFFER_BYTES  # socketserver's default is 8192

        def __init__(self, address, dispatcher, owner: "OscSource"):
            self._owner = owner
            super().__init__(address, dispatcher)

        def verify_request(self, request, client_address) -> bool:
            owner = self._owner
            if owner.allow is not None and not owner.allow(client_address[0]):
                owner._reject("not_allowed", f"OSC datagram from {client_address[0]}:{client_address[1]}, which is not "
                                             f"in the allow-list {owner.allow!r}")
                return False
            if not owner._buckets.take(client_address[:2], 1 + len(request[0]) // COST_BYTES, time.monotonic()):
                owner.rejects.reject("rate", f"OSC datagram from {client_address[0]} beyond the budget "
                                             f"({owner._buckets.describe()} datagrams/s)", remember=False)
                return False
            ok = super().verify_request(request, client_address)
            if not ok:
                self._owner._reject("osc_parse", f"datagram of {len(request[0])} bytes is not an OSC message or bundle")
            return ok

        def finish_request(self, request, client_address) -> None:
            data = request[0]
            if len(data) >= UDP_BUFFER_BYTES:
                self._owner._reject("oversized", f"OSC datagram of more than {UDP_BUFFER_BYTES - 1} bytes")
                return
            try:
                OscPacket(data)  # python-osc's dispatcher swallows parse errors: count them here
            except ParseError as exc:
                self._owner._reject("osc_parse", f"malformed OSC packet: {exc}")
                return
            super().finish_request(request, client_address)

        def service_actions(self) -> None:
            self._owner._flush_stale()

        def handle_error(self, request, client_address) -> None:
            log.exception("osc source: error handling a packet")
            self._owner._reject("internal", "error handling an OSC packet (see the log)")

    return _Server


class OscSource(_ThreadedSource):
    """KinectV2-OSC receiver (python-osc ``BlockingOSCUDPServer`` in a daemon thread).

    Joint messages are gathered per body; a frame (one body, camera frame, metres, ``t`` = the
    monotonic receipt time of that frame's first joint message) is emitted as soon as every
    joint of the sensor's map arrived, or ``timeout_s`` (40 ms) after the first one, missing
    joints filled as not tracked at (0, 0, 0). A joint arriving twice before its frame is
    complete starts a new frame (the old one is emitted first). Body ids are the TrackingIds.

    ``group_s`` > 0 (e.g. 0.005): completed bodies are held and emitted together as one
    multi-body frame once no body completed for ``group_s`` (checked every ``poll_s``), or as
    soon as a held body's next frame begins. KinectV2-OSC sends all bodies of one sensor frame
    in a burst, so this yields one ``skel/1`` frame per sensor frame with every visible person
    -- what a consumer that replaces its body set on each frame needs -- for up to
    ~max(group_s, poll_s) of extra latency. With 0 (the default) each body is its own frame.
    ``sensor`` picks the joint map (kinect_v2 names by default; kinect_v1 and azure_kinect use
    the names of :mod:`app.skeleton.joints`).

    Bounded intake (:mod:`app.skeleton.intake`): ``allow`` (sender IPs, others ``not_allowed``),
    ``max_datagram_hz`` per sender (``rate``), and assembled frames go through latest-wins
    slots keyed by (sensor, body ids), delivered at most ``max_rate_hz`` per key on ``clock``
    (the receiver's clock for ``received_s`` and the rate limit; the assembly timeouts use
    :func:`time.monotonic`)."""

    kind = "osc"

    def __init__(self, host: str, port: int, sink, rejects: RejectCounter | None = None, sensor: str = "kinect_v2",
                 *, timeout_s: float = 0.04, units: str = "m", poll_s: float = 0.01, group_s: float = 0.0,
                 allow=None, max_rate_hz: float | None = DEFAULT_MAX_RATE_HZ,
                 max_datagram_hz: float | None = DEFAULT_OSC_DATAGRAM_HZ, max_total_hz: float | None = DEFAULT_OSC_TOTAL_HZ,
                 clock=time.monotonic):
        from pythonosc.dispatcher import Dispatcher

        super().__init__(sink, rejects, clock=clock)
        self.allow = _allow_list(allow)
        self._buckets = _Buckets(max_datagram_hz, max_total_hz)
        self.intake = Intake(self._deliver, self.rejects, max_rate_hz=max_rate_hz)
        if sensor not in SENSOR_MAPS:
            raise ParamError("sensor", f"unknown sensor {sensor!r}; choose one of {', '.join(SENSOR_MAPS)}")
        if units not in UNITS:
            raise ParamError("units", f"must be one of {', '.join(UNITS)}, got {units!r}")
        if not (isinstance(timeout_s, (int, float)) and 0.001 <= timeout_s <= 5.0):
            raise ParamError("timeout_s", f"must be in [0.001, 5] s, got {timeout_s!r}")
        self.sensor = sensor
        self.units = units
        self.timeout_s = float(timeout_s)
        if not (isinstance(group_s, (int, float)) and 0.0 <= group_s <= 0.1):
            raise ParamError("group_s", f"must be in [0, 0.1] s (0: one frame per body), got {group_s!r}")
        self.group_s = float(group_s)
        self._ready: dict[int, dict] = {}  # completed bodies held for a multi-body frame (group_s > 0)
        self._ready_s = 0.0
        self._poll_s = float(poll_s)
        self._names = SENSOR_MAPS[sensor].joints
        self._index = {n: k for k, n in enumerate(self._names)}
        self._pending: dict[int, dict] = {}
        self.messages = 0
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(self._on_message)
        self.host = host
        _check_port(port)
        try:
            self._server = _osc_server_class()((host, port), dispatcher, self)
        except OSError as exc:
            raise ParamError("port", f"cannot bind OSC/UDP {host}:{port}: {exc.strerror or exc}") from None
        except (socket.gaierror, UnicodeError) as exc:
            raise ParamError("host", f"cannot resolve {host!r}: {exc}") from None
        self.port = self._server.server_address[1]

    def _where(self) -> str:
        return str(self.port)

    def _wake(self) -> None:
        if self._thread.is_alive():
            self._server.shutdown()  # returns once serve_forever has left (<= poll_s)

    def _close(self) -> None:
        self._server.server_close()

    def _run(self) -> None:
        # serve_forever is entered at least once, so a shutdown() that comes before it still returns
        while True:
            try:
                self._server.serve_forever(poll_interval=self._poll_s)
                return  # shutdown() was called
            except Exception:  # noqa: BLE001  (never die: log, count, serve on)
                log.exception("osc source: server loop error")
                self._reject("internal", "OSC server loop error (see the log)")
                if self._pause(0.01):
                    return

    # -- message handling (server thread only) ----------------------------------------
    def _on_message(self, address: str, *args) -> None:
        try:
            self.messages += 1
            self._handle(address, args)
        except Exception as exc:  # noqa: BLE001
            log.exception("osc source: unexpected error on %s", address)
            self._reject("internal", f"unexpected {type(exc).__name__} on {address[:60]!r}: {exc}")

    def _handle(self, address: str, args) -> None:
        parts = address.split("/")
        # "/bodies/{id}/joints/{name}" -> ["", "bodies", id, "joints", name]
        if len(parts) != 5 or parts[0] != "" or parts[1] != "bodies" or parts[3] not in ("joints", "hands"):
            self._reject("osc_address", f"unexpected OSC address {address[:80]!r}; expected /bodies/ID/joints/NAME "
                                        "or /bodies/ID/hands/Left|Right")
            return
        bid_s = parts[2]
        if not bid_s.isdigit() or not 0 <= int(bid_s) < 2**64:
            self._reject("osc_address", f"body id {bid_s[:30]!r} in {address[:80]!r} is not a 64-bit unsigned integer")
            return
        if parts[3] == "hands":
            if parts[4] not in ("Left", "Right"):
                self._reject("osc_address", f"hand {parts[4][:20]!r} in {address[:80]!r}; expected Left or Right")
            return  # hand states are not used
        j = self._index.get(parts[4])
        if j is None:
            self._reject("osc_joint", f"unknown {self.sensor} joint {parts[4][:30]!r} in {address[:80]!r}")
            return
        if len(args) not in (3, 4):
            self._reject("osc_value", f"{address[:80]}: expected x, y, z, trackingState, got {len(args)} arguments")
            return
        xyz = []
        for v in args[:3]:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self._reject("osc_value", f"{address[:80]}: coordinates must be numbers, got {type(v).__name__}")
                return
            v = float(v)
            if not math.isfinite(v):
                self._reject("non_finite", f"{address[:80]}: coordinate {v}")
                return
            xyz.append(v)
        state = TRACKED
        if len(args) == 4:
            state = OSC_STATES.get(args[3]) if isinstance(args[3], str) else None
            if state is None:
                self._reject("osc_value", f"{address[:80]}: trackingState {str(args[3])[:20]!r}; expected one of "
                                          f"{', '.join(OSC_STATES)}")
                return
        self._add_joint(int(bid_s), j, xyz, state)

    def _add_joint(self, bid: int, j: int, xyz, state: int) -> None:
        now = time.monotonic()
        if bid in self._ready:  # this body's next sensor frame began: the held group goes out
            self._emit_ready()
        p = self._pending.get(bid)
        if p is not None and p["seen"][j]:
            self._complete(bid)  # a new frame of this body began before the old one completed
            if bid in self._ready:
                self._emit_ready()
            p = None
        if p is None:
            if len(self._pending) >= MAX_BODIES:  # bounded: the oldest pending body goes out first
                self._complete(min(self._pending, key=lambda b: self._pending[b]["t0"]))
            n = len(self._names)
            p = {"t0": now, "xyz": np.zeros((n, 3)), "state": np.zeros(n, dtype=np.int8), "seen": np.zeros(n, bool)}
            self._pending[bid] = p
        p["xyz"][j] = xyz
        p["state"][j] = state
        p["seen"][j] = True
        if p["seen"].all():
            self._complete(bid)

    def _flush_stale(self) -> None:
        try:
            now = time.monotonic()
            for bid in [b for b, p in self._pending.items() if now - p["t0"] >= self.timeout_s]:
                self._complete(bid)
            if self._ready and now - self._ready_s >= self.group_s:
                self._emit_ready()
            self.intake.deliver_due(self._clock())
        except Exception as exc:  # noqa: BLE001
            log.exception("osc source: flush failed")
            self._reject("internal", f"unexpected {type(exc).__name__} while flushing: {exc}")

    def _complete(self, bid: int) -> None:
        """Body ``bid``'s joints are all in (or timed out): emit it, or hold it for the group."""
        p = self._pending.pop(bid)
        p["state"] = np.where(p["seen"], p["state"], NOT_TRACKED)
        if self.group_s <= 0.0:
            self._emit({bid: p})
            return
        if bid in self._ready or len(self._ready) >= MAX_BODIES:
            self._emit_ready()
        self._ready[bid] = p
        self._ready_s = time.monotonic()

    def _emit_ready(self) -> None:
        ready, self._ready = self._ready, {}
        if ready:
            self._emit(ready)

    def _emit(self, bodies: dict) -> None:
        obj = {
            "schema": SCHEMA, "t": min(p["t0"] for p in bodies.values()), "sensor": self.sensor, "units": self.units,
            "frame": "camera",
            "bodies": [{"id": bid, "joints": [[float(x), float(y), float(z), int(st)]
                                              for (x, y, z), st in zip(p["xyz"], p["state"])]}
                       for bid, p in bodies.items()],
        }
        try:
            frame = parse_frame(obj)
        except FrameError as exc:
            self._reject(exc)
            return
        now = self._clock()
        if self.intake.offer((self.sensor, tuple(sorted(bodies))), frame.t_s, frame, now):
            self.intake.deliver_due(now)


__all__ = ["OscSource", "OSC_STATES"]
