"""Skeleton sources over real loopback sockets and files: valid frames delivered, garbage
counted and never fatal. The file source runs in the test's thread on an injected clock, a UDP
source turn by turn (:meth:`UdpSource.poll`: a datagram sent over loopback waits in the socket
when ``sendto`` returns); the tests of real sockets with threads (and of real-time waits) are
marked ``realtime``."""

from __future__ import annotations

import errno
import json
import queue
import socket
import time

import numpy as np
import pytest

from app.errors import ParamError
from app.inputs import make_source
from app.skeleton.flood import standing_pose
from app.skeleton.format import FrameError, RejectCounter, frame_to_bytes, parse_frame
from app.skeleton.frame import Body, SkeletonFrame
from app.skeleton.joints import KINECT_V2_JOINTS
from app.skeleton.sources import ApiSource, FileSource, OscSource, UdpSource

WAIT_S = 3.0


def _frame(t=1.0, bid=1, sensor="kinect_v1", n=None, x0=0.0) -> SkeletonFrame:
    """A standing person (a plausible body size); ``n``: a wrong joint count, for the rejects."""
    joints = standing_pose(sensor, (x0, 0.1, 0.0))
    if n is not None:
        joints = np.resize(joints, (n, 3))
    state = np.full(len(joints), 2, dtype=np.int8)
    return SkeletonFrame(t_s=t, sensor=sensor, units="m", frame="camera", bodies=(Body(bid, joints, state),))


def _wire(t=1.0, **kw) -> dict:
    return _frame(t, **kw).to_json()


class Collector:
    def __init__(self, fail_first: int = 0):
        self.q: queue.Queue = queue.Queue()
        self.fail_first = fail_first

    def __call__(self, frame, received_s):
        assert isinstance(received_s, float)
        if self.fail_first > 0:
            self.fail_first -= 1
            raise RuntimeError("sink failure (test)")
        self.q.put((frame, received_s))

    def drain(self) -> list:
        """The frames delivered so far, without waiting (a source run in the test's thread)."""
        out = []
        while not self.q.empty():
            out.append(self.q.get_nowait()[0])
        return out

    def take(self, n: int, timeout_s: float = WAIT_S) -> list:
        out = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n:
            try:
                out.append(self.q.get(timeout=max(0.0, deadline - time.monotonic()))[0])
            except queue.Empty:
                break
        return out


def _until(cond, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def _same(a: SkeletonFrame, b: SkeletonFrame) -> bool:
    return a.to_json() == b.to_json()


class ManualClock:
    """A clock that moves only when the test moves it, or the source sleeps on it."""

    def __init__(self, t=100.0):
        self.t = t
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s


# ------------------------------------------------------------------------------ UDP
@pytest.fixture
def udp():
    """A UDP source driven in the test's thread: ``send(data)`` puts a datagram in its socket and
    gives the source one turn (``clock`` moves a frame period ahead first, so nothing waits for
    the rate limit)."""
    rc, sink, clock = RejectCounter(), Collector(), ManualClock()
    src = UdpSource("127.0.0.1", 0, sink, rc, clock=clock)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(data):
        tx.sendto(data, ("127.0.0.1", src.port))
        clock.t += 1.0
        src.poll(0.0)

    yield src, sink, rc, send
    tx.close()
    src.stop()


def test_udp_delivers_valid_frames(udp):
    src, sink, rc, send = udp
    assert src.port > 0
    frames = [_frame(t=0.1 * k, x0=0.01 * k) for k in range(5)]
    got = []
    for f in frames:  # one at a time (a burst would be latest-frame-wins: see test_intake)
        send(frame_to_bytes(f))
        got += sink.drain()
    assert len(got) == 5 and all(_same(a, b) for a, b in zip(got, frames))
    assert rc.accepted == 5 and rc.total == 0


def test_udp_garbage_is_counted_and_never_fatal(udp):
    src, sink, rc, send = udp
    bad = {
        "bad_json": [b"not json", b"\xff\xfe\x00", b"[1, 2, 3]", b""],
        "schema": [json.dumps({**_wire(), "schema": "skel/0"}).encode()],
        "non_finite": [frame_to_bytes(_frame()).replace(b'"t":1.0', b'"t":NaN'),
                       json.dumps(_wire()).replace("0.1,", "NaN,", 1).encode()],
        "joint_count": [json.dumps({**_wire(), "bodies": [{"id": 1, "joints": _wire()["bodies"][0]["joints"][:19]}]}).encode(),
                        json.dumps(_wire(sensor="kinect_v2", n=20)).encode()],
    }
    expected = {k: len(v) for k, v in bad.items()}
    for datagrams in bad.values():
        for d in datagrams:
            send(d)
    # 70 KB cannot leave this host as one UDP datagram over IPv4 (payload limit 65507 bytes):
    try:
        send(b"{" + b" " * 70_000 + b"}")
        sent_70k = True
    except OSError as exc:
        assert exc.errno in (errno.EMSGSIZE, errno.ENOBUFS)
        sent_70k = False
    # ... so the size path is exercised with the largest datagram IPv4 carries: 65507 bytes of
    # invalid JSON (within MAX_DATAGRAM_BYTES, so it is bad_json, not oversized)
    send(b"{" + b"x" * 65505 + b"}")
    expected["bad_json"] += 1
    if sent_70k:  # some stack accepted it: it must then be counted oversized
        expected["oversized"] = 1
    # the source keeps delivering after all that
    good = _frame(t=5.0)
    send(frame_to_bytes(good))
    got = sink.drain()
    assert len(got) == 1 and _same(got[0], good)
    snap = rc.snapshot()
    assert snap.rejected == sum(expected.values())
    for reason, n in expected.items():
        assert snap.by_reason.get(reason, 0) == n, (reason, snap.by_reason)
    assert snap.accepted == 1


def test_udp_oversized_over_ipv6_loopback():
    """IPv6 carries UDP payloads up to 65527 bytes: one above MAX_DATAGRAM_BYTES (65507) is
    'oversized' (checked before decoding)."""
    try:
        tx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        tx.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback here")
    rc, sink = RejectCounter(), Collector()
    src = UdpSource("::1", 0, sink, rc, clock=ManualClock())
    try:
        try:
            tx.sendto(b"{" + b" " * 65518 + b"}", ("::1", src.port))  # 65520 bytes
        except OSError:
            pytest.skip("IPv6 loopback refuses 65520-byte datagrams")
        src.poll(0.0)
        assert rc.count("oversized") == 1
        good = _frame()
        tx.sendto(frame_to_bytes(good), ("::1", src.port))
        assert src.poll(0.0) == 1 and len(sink.drain()) == 1
    finally:
        tx.close()
        src.stop()


def test_udp_survives_a_failing_sink():
    rc, sink = RejectCounter(), Collector(fail_first=2)
    src = UdpSource("127.0.0.1", 0, sink, rc, max_rate_hz=None, clock=ManualClock())
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in range(3):
            tx.sendto(frame_to_bytes(_frame(t=float(k))), ("127.0.0.1", src.port))
            assert src.poll(0.0) == 1 and src.frames == k + 1
        got = sink.drain()
        assert len(got) == 1 and got[0].t_s == 2.0
        assert src.sink_errors == 2 and src.frames == 3
    finally:
        tx.close()
        src.stop()


@pytest.mark.realtime
def test_udp_survives_a_failing_sink_and_stops_quickly():
    """The same in the source's own thread; stop() returns within ~poll_s."""
    rc, sink = RejectCounter(), Collector(fail_first=2)
    src = UdpSource("127.0.0.1", 0, sink, rc, max_rate_hz=None).start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in range(3):
            tx.sendto(frame_to_bytes(_frame(t=float(k))), ("127.0.0.1", src.port))
            assert _until(lambda: src.frames == k + 1)
        got = sink.take(1)
        assert len(got) == 1 and got[0].t_s == 2.0
        assert src.sink_errors == 2 and src.frames == 3
    finally:
        tx.close()
        t0 = time.monotonic()
        src.stop()
        assert time.monotonic() - t0 < 1.0
    assert not src.running


# ------------------------------------------------------------------------------ OSC
OSC_POSE = standing_pose("kinect_v2", (2.0, -0.2, -1.0))  # camera space [m]: a standing person


def _send_body(client, bid, joints=KINECT_V2_JOINTS, state=lambda i: "Tracked", hands=True):
    for i, name in enumerate(joints):
        client.send_message(f"/bodies/{bid}/joints/{name}", [*OSC_POSE[i].tolist(), state(i)])
    if hands:
        client.send_message(f"/bodies/{bid}/hands/Left", ["Open", "High"])
        client.send_message(f"/bodies/{bid}/hands/Right", ["Closed", "Low"])


@pytest.fixture
def osc():
    from pythonosc.udp_client import SimpleUDPClient

    rc, sink = RejectCounter(), Collector()
    src = OscSource("127.0.0.1", 0, sink, rc, timeout_s=0.25).start()  # a loaded test machine: no partial frames
    yield src, sink, rc, SimpleUDPClient("127.0.0.1", src.port)
    src.stop()


@pytest.mark.realtime
def test_osc_full_body_gives_one_frame(osc):
    src, sink, rc, client = osc
    bid = 72057594037927936 + 12345  # Kinect v2 TrackingIds are 64-bit
    states = ("Tracked", "Inferred", "NotTracked")
    _send_body(client, bid, state=lambda i: states[i % 3])
    got = sink.take(1)
    assert len(got) == 1
    f = got[0]
    assert (f.sensor, f.units, f.frame, len(f.bodies)) == ("kinect_v2", "m", "camera", 1)
    b = f.bodies[0]
    assert b.id == bid and b.joints.shape == (25, 3)
    np.testing.assert_allclose(b.joints, OSC_POSE, atol=1e-6)  # OSC floats are 32-bit
    assert list(b.state) == [(2, 1, 0)[i % 3] for i in range(25)]
    parse_frame(f.to_json())  # a valid skel/1 frame
    time.sleep(0.1)
    assert sink.q.empty() and rc.total == 0 and rc.accepted == 1  # hands ignored, no partial frame


@pytest.mark.realtime
def test_osc_two_bodies_and_consecutive_frames(osc):
    src, sink, rc, client = osc
    _send_body(client, 1)
    _send_body(client, 2)
    _send_body(client, 1)
    got = sink.take(3)
    assert [f.bodies[0].id for f in got] == [1, 2, 1]
    assert all(int((f.bodies[0].state == 2).sum()) == 25 for f in got)


@pytest.mark.realtime
def test_osc_partial_body_flushed_on_timeout(osc):
    src, sink, rc, client = osc
    _send_body(client, 7, joints=KINECT_V2_JOINTS[:10], hands=False)
    got = sink.take(1, timeout_s=1.0)
    assert len(got) == 1
    st = got[0].bodies[0].state
    assert list(st[:10]) == [2] * 10 and list(st[10:]) == [0] * 15


@pytest.mark.realtime
def test_osc_garbage_is_counted(osc):
    src, sink, rc, client = osc
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.sendto(b"definitely not OSC", ("127.0.0.1", src.port))
    raw.sendto(b"/bodies\x00,ff\x00\x00\x00", ("127.0.0.1", src.port))  # truncated arguments
    raw.close()
    client.send_message("/something/else", [1.0])
    client.send_message("/bodies/abc/joints/Head", [0.0, 0.0, 1.0, "Tracked"])
    client.send_message("/bodies/3/joints/Tail", [0.0, 0.0, 1.0, "Tracked"])
    client.send_message("/bodies/3/joints/Head", [0.0, 0.0, 1.0, "Maybe"])
    client.send_message("/bodies/3/joints/Head", [0.0, 1.0])
    client.send_message("/bodies/3/joints/Head", ["a", 0.0, 1.0, "Tracked"])
    client.send_message("/bodies/3/hands/Middle", ["Open", "High"])
    assert _until(lambda: rc.total >= 9)
    by = rc.snapshot().by_reason
    assert by.get("osc_parse") == 2 and by.get("osc_address") == 3 and by.get("osc_joint") == 1
    assert by.get("osc_value") == 3
    _send_body(client, 4)  # still working
    got = sink.take(1)
    assert len(got) == 1 and got[0].bodies[0].id == 4
    assert src.running


@pytest.mark.realtime
def test_osc_legacy_three_arguments_and_kinect_v1_names():
    from pythonosc.udp_client import SimpleUDPClient

    from app.skeleton.joints import KINECT_V1_JOINTS

    rc, sink = RejectCounter(), Collector()
    src = OscSource("127.0.0.1", 0, sink, rc, sensor="kinect_v1").start()
    try:
        c = SimpleUDPClient("127.0.0.1", src.port)
        pose = standing_pose("kinect_v1", (0.0, 0.0, 1.5))
        for i, name in enumerate(KINECT_V1_JOINTS):
            c.send_message(f"/bodies/5/joints/{name}", pose[i].tolist())
        got = sink.take(1)
        assert len(got) == 1 and got[0].sensor == "kinect_v1" and got[0].bodies[0].joints.shape == (20, 3)
        assert (got[0].bodies[0].state == 2).all()
    finally:
        src.stop()
    with pytest.raises(ParamError):
        OscSource("127.0.0.1", 0, sink, rc, sensor="kinect_v3")


# ------------------------------------------------------------------------------ file
def _write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def test_file_source_fast_delivers_valid_lines_and_counts_invalid(tmp_path):
    good = [_frame(t=0.1 * k, x0=0.01 * k) for k in range(6)]
    lines = ["# recorded by a test", ""]
    for k, f in enumerate(good):
        lines.append(frame_to_bytes(f).decode())
        if k == 1:
            lines += ["{broken", "   "]
        if k == 3:
            lines.append(json.dumps({**f.to_json(), "sensor": "kinect_v9"}))
            lines.append(json.dumps({**f.to_json(), "t": float("inf")}))
    p = _write(tmp_path / "rec.ndjson", lines)
    rc, sink = RejectCounter(), Collector()
    src = FileSource(p, sink, rc, realtime=False).run()
    assert src.done.is_set() and not src.running and src.lines == len(lines)
    got = sink.drain()
    assert len(got) == 6 and all(_same(a, b) for a, b in zip(got, good))
    by = rc.snapshot().by_reason
    assert by == {"bad_json": 1, "sensor": 1, "non_finite": 1}, by
    assert "rec.ndjson:" in rc.snapshot().last_message
    assert rc.accepted == 6 and src.frames == 6


def test_file_source_oversized_line_and_missing_file(tmp_path):
    p = _write(tmp_path / "big.ndjson", ['{"x": "' + "a" * 300_000 + '"}', frame_to_bytes(_frame()).decode()])
    rc, sink = RejectCounter(), Collector()
    FileSource(p, sink, rc, realtime=False).run()
    assert len(sink.drain()) == 1 and rc.count("oversized") == 1
    assert rc.snapshot().last_message.startswith("big.ndjson:1: line longer than")
    with pytest.raises(ParamError):
        FileSource(tmp_path / "nope.ndjson", sink, rc)
    with pytest.raises(ParamError):
        FileSource(p, sink, rc, speed=0.0)


class ReceivedAt(Collector):
    def __init__(self):
        super().__init__()
        self.received: list[float] = []

    def __call__(self, frame, received_s):
        self.received.append(received_s)
        super().__call__(frame, received_s)


def test_file_source_realtime_pacing(tmp_path):
    """Frame k goes out (t_k - t_0) / speed after the first, on the injected clock; received_s is read on it."""
    p = _write(tmp_path / "paced.ndjson", [frame_to_bytes(_frame(t=10.0 + 0.1 * k)).decode() for k in range(4)])
    for speed in (1.0, 3.0):
        sink, clock = ReceivedAt(), ManualClock()
        src = FileSource(p, sink, RejectCounter(), realtime=True, speed=speed, clock=clock, sleep=clock.sleep).run()
        assert src.done.is_set() and len(sink.drain()) == 4
        np.testing.assert_allclose(clock.slept, [0.1 / speed] * 3, rtol=1e-9)
        np.testing.assert_allclose(sink.received, [100.0 + 0.1 * k / speed for k in range(4)], rtol=1e-12)
        assert src.stats()["last_received_s"] == sink.received[-1]


@pytest.mark.realtime
def test_file_source_stop_interrupts_a_long_pause(tmp_path):
    """The default pause is a real-time wait that stop() cuts short."""
    p = _write(tmp_path / "slow.ndjson", [frame_to_bytes(_frame(t=t)).decode() for t in (1.0, 61.0)])
    sink = Collector()
    src = FileSource(p, sink, RejectCounter(), realtime=True).start()
    assert len(sink.take(1)) == 1  # the second frame is a minute away
    src.stop()
    assert not src.running and src.done.is_set() and src.frames == 1


def test_file_source_stop_during_a_pause_ends_the_replay(tmp_path):
    """The same on the injected clock: a stop that comes while the source pauses ends it there."""
    p = _write(tmp_path / "slow.ndjson", [frame_to_bytes(_frame(t=t)).decode() for t in (1.0, 61.0, 62.0)])
    sink, clock = Collector(), ManualClock()

    def sleep(s):
        clock.sleep(s)
        src.stop()

    src = FileSource(p, sink, RejectCounter(), realtime=True, clock=clock, sleep=sleep)
    src.run()
    assert clock.slept == [60.0] and len(sink.drain()) == 1
    assert not src.running and src.done.is_set() and src.frames == 1


def test_a_failing_loop_is_counted_never_raised(tmp_path, monkeypatch):
    """The shared safe-run wrapper: an exception escaping a source's loop is counted as
    ``internal``; the file source still reports done."""
    p = _write(tmp_path / "a.ndjson", [frame_to_bytes(_frame()).decode()])
    import app.skeleton.file

    rc = RejectCounter()
    src = FileSource(p, Collector(), rc, realtime=False)
    monkeypatch.setattr(app.skeleton.file, "NdjsonReader", lambda *a: 1 / 0)
    src.run()
    assert src.done.is_set()
    assert rc.count("internal") == 1 and "ZeroDivisionError" in rc.snapshot().last_message


@pytest.mark.realtime
def test_stop_before_start_and_right_after_start():
    rc = RejectCounter()
    for make in (lambda: UdpSource("127.0.0.1", 0, Collector(), rc), lambda: OscSource("127.0.0.1", 0, Collector(), rc)):
        make().stop()  # never started: releases the port, no thread to join
        src = make().start()
        src.stop()  # before the thread is (surely) in its loop: still returns
        assert not src.running
    with pytest.raises(ParamError, match="clock"):
        UdpSource("127.0.0.1", 0, Collector(), rc, clock=123)


def test_file_source_loop_keeps_time_increasing(tmp_path):
    p = _write(tmp_path / "loop.ndjson", [frame_to_bytes(_frame(t=0.1 * k)).decode() for k in range(3)])
    got = []

    def sink(frame, received_s):
        got.append(frame)
        if len(got) == 9:
            src.stop()  # the sink ends the endless replay

    src = FileSource(p, sink, RejectCounter(), realtime=False, loop=True)
    src.run()
    assert len(got) == 9 and src.passes == 3 and src.lines == 9
    t = [f.t_s for f in got]
    assert all(b > a for a, b in zip(t, t[1:]))
    np.testing.assert_allclose(t[:6], [0.0, 0.1, 0.2, 0.3, 0.4, 0.5], atol=1e-9)
    assert not src.running


# ------------------------------------------------------------------------------ API
def test_api_source_push():
    rc, sink = RejectCounter(), Collector()
    api = ApiSource(sink, rc)
    f = api.push(frame_to_bytes(_frame(t=2.0)))
    assert f.t_s == 2.0 and sink.take(1)[0] is f
    f2 = api.push(_wire(t=3.0))
    assert f2.t_s == 3.0
    api.push(json.dumps(_wire(t=4.0)))
    with pytest.raises(FrameError) as ei:
        api.push(b'{"schema": "skel/1"}')
    assert ei.value.reason == "missing_field"
    with pytest.raises(FrameError):
        api.push([1, 2, 3])
    with pytest.raises(FrameError) as ei:
        api.push(b"{" + b" " * 300_000 + b"}")
    assert ei.value.reason == "oversized"
    assert rc.accepted == 3 and rc.total == 3 and api.frames == 3


# ------------------------------------------------------------------------------ factory
def test_make_source_specs(tmp_path):
    rc = RejectCounter()
    sink = Collector()
    assert make_source("sim:exp2", sink, rc) is None
    p = _write(tmp_path / "a.ndjson", [frame_to_bytes(_frame()).decode()])
    clock = ManualClock()
    fs = make_source(f"file:{p}", sink, rc, realtime=False, clock=clock, sleep=clock.sleep)
    assert isinstance(fs, FileSource) and fs.realtime is False and fs._clock is clock
    u = make_source("udp:127.0.0.1:0", sink, rc)
    try:
        assert isinstance(u, UdpSource) and u.port > 0
        with pytest.raises(ParamError, match="cannot bind"):
            make_source(f"udp:127.0.0.1:{u.port}", sink, rc)  # port taken
    finally:
        u.stop()
    o = make_source("osc:127.0.0.1:0", sink, rc, sensor="kinect_v2", timeout_s=0.05)
    try:
        assert isinstance(o, OscSource) and o.timeout_s == 0.05
    finally:
        o.stop()


@pytest.mark.parametrize("spec", [
    "", "exp2", "tcp:127.0.0.1:9000", "udp:127.0.0.1", "udp::9000", "udp:127.0.0.1:99999", "udp:127.0.0.1:port",
    "osc:[::1]9000", "file:", "file:/definitely/not/here.ndjson", "sim:nonexistent", 42, None,
])
def test_make_source_rejects_bad_specs(spec):
    with pytest.raises(ParamError) as ei:
        make_source(spec, lambda f, r: None, RejectCounter())
    msg = str(ei.value)
    if not str(spec).startswith("file:/"):
        assert "udp:HOST:PORT" in msg and "file:PATH.ndjson" in msg and "osc:HOST:PORT" in msg and "sim:NAME" in msg


def test_make_source_rejects_unknown_options():
    with pytest.raises(ParamError, match="sensor"):
        make_source("udp:127.0.0.1:0", lambda f, r: None, RejectCounter(), sensor="kinect_v2")


@pytest.mark.realtime
def test_osc_group_bodies_of_one_sensor_frame():
    """group_s > 0: the bodies KinectV2-OSC sends in one burst become one multi-body frame."""
    from pythonosc.udp_client import SimpleUDPClient

    rc, sink = RejectCounter(), Collector()
    src = OscSource("127.0.0.1", 0, sink, rc, group_s=0.05).start()
    try:
        c = SimpleUDPClient("127.0.0.1", src.port)
        _send_body(c, 11)
        _send_body(c, 22)
        got = sink.take(1)
        assert len(got) == 1 and [b.id for b in got[0].bodies] == [11, 22]
        _send_body(c, 11)  # the next sensor frame of body 11 alone
        time.sleep(0.005)
        _send_body(c, 11)  # ... and the one after: the held frame goes out at once
        got = sink.take(2)
        assert [[b.id for b in f.bodies] for f in got] == [[11], [11]]
        assert rc.total == 0
    finally:
        src.stop()
    with pytest.raises(ParamError):
        OscSource("127.0.0.1", 0, sink, rc, group_s=-1.0)
