"""Bounded skeleton intake (issue 9, item 5): latest-frame-wins over a real loopback socket,
sender allow-lists, t order, body size, the accepted counter. No timed assertions: where
timing matters the source gets an injected clock, and a UDP source is driven turn by turn in
the test's thread (:meth:`UdpSource.poll`; a datagram sent over loopback waits in the socket
when ``sendto`` returns); the tests of real sockets with threads are marked ``realtime``."""

from __future__ import annotations

import queue
import socket
import time

import numpy as np
import pytest

from app.errors import ParamError
from app.inputs import make_source
from app.skeleton.body_size import body_height_m
from app.skeleton.flood import run_flood, standing_frame, standing_pose
from app.skeleton.format import FrameError, RejectCounter, frame_to_bytes, merge_reject_json, parse_frame
from app.skeleton.frame import Body, SkeletonFrame
from app.skeleton.intake import AllowList, Intake, _Buckets
from app.skeleton.joints import SENSOR_MAPS
from app.skeleton.sources import ApiSource, FileSource, OscSource, UdpSource
from tests.test_sources import _until  # the same wait-for-a-thread helper

WAIT_S = 3.0


class Clock:
    """A hand-driven receiver clock."""

    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class Sink:
    def __init__(self):
        self.q: queue.Queue = queue.Queue()

    def __call__(self, frame, received_s):
        self.q.put(frame)

    def take(self, n, timeout_s=WAIT_S):
        out = []
        deadline = time.monotonic() + timeout_s
        while len(out) < n:
            try:
                out.append(self.q.get(timeout=max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                break
        return out




def _wire(t, **kw) -> bytes:
    return frame_to_bytes(standing_frame(t, **kw))


def _turn(src) -> int:
    """One turn of a source that runs in the test's thread (what waits in its socket)."""
    return src.poll(0.0)


def _send_all(port, datagrams, bind=("127.0.0.1", 0), tx=None):
    """Send from ``tx`` (one sender: one stream), or from a fresh socket bound to ``bind``."""
    own = tx is None
    if own:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.bind(bind)
    try:
        for d in datagrams:
            tx.sendto(d, ("127.0.0.1", port))
    finally:
        if own:
            tx.close()


# ------------------------------------------------------------------ latest-frame-wins
def test_a_burst_on_a_real_socket_delivers_only_the_newest_and_counts_the_rest():
    clock, sink, rc = Clock(), Sink(), RejectCounter()
    src = UdpSource("127.0.0.1", 0, sink, rc, clock=clock, max_datagram_hz=None)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # 30 frames wait in the socket: one drain batch reads them all
        _send_all(src.port, [_wire(1.0 + k / 30) for k in range(30)], tx=tx)
        assert _turn(src) == 1
        got = sink.take(1)
        assert len(got) == 1 and got[0].t_s == pytest.approx(1.0 + 29 / 30)
        assert rc.accepted + rc.total == 30
        assert rc.accepted == 1 and rc.count("superseded") == 29 and rc.total == 29
        # the clock does not move: the next frame waits in its slot (the rate limit) ...
        _send_all(src.port, [_wire(3.0)], tx=tx)
        assert _turn(src) == 0 and src.intake.pending == 1
        assert sink.q.empty() and rc.accepted == 1
        # ... until 1/120 s has passed on the receiver's clock
        clock.t += 1.0 / 120.0
        assert _turn(src) == 1
        got = sink.take(1)
        assert len(got) == 1 and got[0].t_s == 3.0 and rc.accepted == 2
        assert src.datagrams == 31 == rc.accepted + rc.total + src.intake.pending
        assert src.stats()["intake"]["superseded"] == 29
    finally:
        tx.close()
        src.stop()


def test_streams_of_different_senders_and_sensors_have_their_own_slot():
    clock, sink, rc = Clock(), Sink(), RejectCounter()
    src = UdpSource("127.0.0.1", 0, sink, rc, clock=clock, max_datagram_hz=None)
    try:
        _send_all(src.port, [_wire(1.0), _wire(2.0), _wire(1.0, sensor="kinect_v2"), _wire(1.5, sensor="kinect_v2")])
        _send_all(src.port, [_wire(5.0)])  # another sender (another port): its own clock, its own slot
        assert _turn(src) == 3
        got = sink.take(3)
        assert sorted((f.sensor, f.t_s) for f in got) == [("kinect_v1", 2.0), ("kinect_v1", 5.0), ("kinect_v2", 1.5)]
        assert rc.count("superseded") == 2 and rc.accepted == 3
    finally:
        src.stop()


def test_the_intake_rate_limit_with_an_injected_clock():
    delivered, rc = [], RejectCounter()
    it = Intake(lambda f, r: delivered.append(f), rc, max_rate_hz=10.0)
    assert it.offer("k", 1.0, "a", 0.0) and it.deliver_due(0.0) == 1  # the first frame: at once
    assert it.offer("k", 2.0, "b", 0.01) and it.deliver_due(0.01) == 0  # 10 ms later: waits
    assert it.next_due() == pytest.approx(0.1)
    assert it.offer("k", 3.0, "c", 0.05)  # replaces b
    assert it.deliver_due(0.0999) == 0 and it.deliver_due(0.1) == 1
    assert delivered == ["a", "c"] and rc.count("superseded") == 1 and it.pending == 0
    with pytest.raises(ParamError):
        Intake(lambda f, r: None, rc, max_rate_hz=-5)


@pytest.mark.realtime
def test_the_flood_benchmark_reports_every_datagram():
    """Bounded (0.2 s, 2000 frames, loopback): not a timing test -- it checks the accounting."""
    r = run_flood(seconds=0.2, rate_hz=10_000)
    assert r["sent"] == 2000 and r["unaccounted"] == 0
    assert r["received"] == r["accepted"] + r["dropped"] + r["pending"]
    assert r["delivered"] == r["accepted"] >= 1
    assert set(r["dropped_by_reason"]) <= {"superseded", "rate"}


# ------------------------------------------------------------------ allow-list
def test_allow_list_drops_and_counts_other_senders():
    sink, rc = Sink(), RejectCounter()
    src = make_source("udp:127.0.0.1:0?allow=127.0.0.2", sink, rc, max_rate_hz=None)
    try:
        assert isinstance(src, UdpSource) and repr(src.allow) == "127.0.0.2/32"
        _send_all(src.port, [_wire(1.0), _wire(2.0)])  # from 127.0.0.1: not allowed
        assert _turn(src) == 0 and rc.count("not_allowed") == 2
        try:
            _send_all(src.port, [_wire(3.0)], bind=("127.0.0.2", 0))  # Linux routes all of 127/8 to lo
        except OSError:
            pytest.skip("cannot send from 127.0.0.2 here")
        assert _turn(src) == 1
        got = sink.take(1)
        assert len(got) == 1 and got[0].t_s == 3.0
        assert rc.accepted == 1 and rc.total == 2 and "not in the allow-list" in rc.snapshot().last_message
    finally:
        src.stop()


def test_allow_list_parsing():
    a = AllowList(["10.0.0.5", "192.168.1.0/24", "::1"])
    assert a("10.0.0.5") and a("192.168.1.77") and a("::1") and a("::ffff:10.0.0.5")
    assert not a("10.0.0.6") and not a("nonsense") and not a("::2")
    sink, rc = Sink(), RejectCounter()
    u = make_source("udp:127.0.0.1:0?allow=127.0.0.1,10.1.0.0/16", sink, rc)
    try:
        assert u.allow("127.0.0.1") and u.allow("10.1.2.3") and not u.allow("10.2.0.1")
    finally:
        u.stop()
    o = make_source("osc:127.0.0.1:0?allow=127.0.0.1", sink, rc)
    try:
        assert isinstance(o, OscSource) and o.allow("127.0.0.1") and not o.allow("10.0.0.1")
    finally:
        o.stop()
    for bad in ("udp:127.0.0.1:0?allow=", "udp:127.0.0.1:0?allow=not-an-ip", "udp:127.0.0.1:0?deny=1.2.3.4",
                "udp:127.0.0.1:0?allow", "udp:127.0.0.1:0?allow=1.2.3.4&allow=1.2.3.5", "file:x.ndjson?allow=1.2.3.4"):
        with pytest.raises(ParamError):
            make_source(bad, sink, rc)


@pytest.mark.realtime
def test_osc_allow_list_drops_other_senders():
    from pythonosc.udp_client import SimpleUDPClient

    sink, rc = Sink(), RejectCounter()
    src = OscSource("127.0.0.1", 0, sink, rc, allow=["127.0.0.2"]).start()
    try:
        SimpleUDPClient("127.0.0.1", src.port).send_message("/bodies/1/joints/Head", [0.0, 0.0, 1.0, "Tracked"])
        assert _until(lambda: rc.count("not_allowed") == 1)
        assert src.messages == 0
    finally:
        src.stop()


# ------------------------------------------------------------------ t order
def test_out_of_order_and_duplicate_t_are_rejected_per_sender_and_sensor():
    sink, rc = Sink(), RejectCounter()
    src = UdpSource("127.0.0.1", 0, sink, rc, max_rate_hz=None, clock=Clock())
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        def send(t, **kw):
            tx.sendto(_wire(t, **kw), ("127.0.0.1", src.port))

        send(2.0)
        assert _turn(src) == 1 and len(sink.take(1)) == 1
        for t in (2.0, 1.0, 1.999):
            send(t)
        assert _turn(src) == 0 and rc.total == 3
        assert rc.count("duplicate_t") == 1 and rc.count("out_of_order") == 2
        send(1.0, sensor="kinect_v2")  # another sensor: its own order
        send(2.5)
        assert _turn(src) == 2
        got = sink.take(2)
        assert sorted((f.sensor, f.t_s) for f in got) == [("kinect_v1", 2.5), ("kinect_v2", 1.0)]
        assert rc.accepted == 3 and rc.total == 3
        assert "older than" in rc.snapshot().last_message or "repeats" in rc.snapshot().last_message
    finally:
        tx.close()
        src.stop()


def test_a_newer_frame_waiting_in_the_slot_wins_over_a_late_older_one():
    delivered, rc = [], RejectCounter()
    it = Intake(lambda f, r: delivered.append(f), rc, max_rate_hz=10.0)
    it.offer("k", 1.0, "a", 0.0)
    it.deliver_due(0.0)
    it.offer("k", 3.0, "c", 0.01)
    assert not it.offer("k", 2.0, "b", 0.02)  # reordered: older than the waiting one
    assert not it.offer("k", 3.0, "c2", 0.03)  # duplicate of the waiting one
    it.deliver_due(1.0)
    assert delivered == ["a", "c"] and rc.count("out_of_order") == 1 and rc.count("duplicate_t") == 1


def test_a_silent_stream_is_forgotten_so_a_restarted_sender_is_accepted():
    delivered, rc = [], RejectCounter()
    it = Intake(lambda f, r: delivered.append(f), rc, max_rate_hz=None, forget_after_s=1.0)
    it.offer("k", 500.0, "old", 0.0)
    it.deliver_due(0.0)
    assert not it.offer("k", 0.1, "x", 0.5)  # within 1 s: out of order
    assert it.offer("k", 0.2, "new", 2.0)  # silent > 1 s: a new stream
    it.deliver_due(2.0)
    assert delivered == ["old", "new"] and rc.count("out_of_order") == 1


def test_file_and_api_sources_reject_t_going_backwards(tmp_path):
    p = tmp_path / "f.ndjson"
    p.write_text("\n".join(_wire(t).decode() for t in (1.0, 2.0, 2.0, 1.5, 3.0)) + "\n")
    sink, rc = Sink(), RejectCounter()
    FileSource(p, sink, rc, realtime=False).run()
    assert [sink.q.get_nowait().t_s for _ in range(sink.q.qsize())] == [1.0, 2.0, 3.0]
    assert rc.count("duplicate_t") == 1 and rc.count("out_of_order") == 1 and rc.accepted == 3
    assert "f.ndjson:4" in rc.snapshot().last_message
    api_rc = RejectCounter()
    api = ApiSource(Sink(), api_rc)
    api.push(_wire(5.0))
    with pytest.raises(FrameError) as ei:
        api.push(_wire(4.0))
    assert ei.value.reason == "out_of_order"
    with pytest.raises(FrameError) as ei:
        api.push(_wire(5.0))
    assert ei.value.reason == "duplicate_t"
    api.push(_wire(5.1))
    assert api_rc.accepted == 2 and api_rc.total == 2


# ------------------------------------------------------------------ body size
def _frame_of(J, state=None, units="m", sensor="kinect_v1") -> dict:
    s = np.full(len(J), 2) if state is None else state
    return {"schema": "skel/1", "t": 1.0, "sensor": sensor, "units": units, "frame": "robot",
            "bodies": [{"id": 1, "joints": [[float(x), float(y), float(z), int(k)] for (x, y, z), k in zip(J, s)]}]}


@pytest.mark.parametrize("sensor", list(SENSOR_MAPS))
def test_metres_declared_as_millimetres_are_rejected(sensor):
    J = standing_pose(sensor, (1.5, 0.0, 0.0))  # metres ...
    with pytest.raises(FrameError) as ei:
        parse_frame(_frame_of(J, units="mm", sensor=sensor))  # ... sent as mm: a 1.7 mm person
    assert ei.value.reason == "body_size" and "metres sent as units 'mm'" in str(ei.value)
    assert parse_frame(_frame_of(J * 1000.0, units="mm", sensor=sensor)).bodies[0].id == 1  # real mm: fine
    assert parse_frame(_frame_of(J, sensor=sensor)).bodies[0].id == 1


def test_giants_and_garbage_are_rejected_but_children_are_not():
    J = standing_pose("kinect_v1")
    for scale in (0.25, 1.6, 3.0):  # 0.43 m, 2.7 m, 5 m tall
        with pytest.raises(FrameError) as ei:
            parse_frame(_frame_of(J * scale))
        assert ei.value.reason == "body_size"
    assert parse_frame(_frame_of(J * 0.5))  # a 0.86 m child
    garbage = np.random.default_rng(1).uniform(-4, 4, (20, 3))
    with pytest.raises(FrameError, match="tall"):
        parse_frame(_frame_of(garbage))
    one_point = np.zeros((20, 3))  # every joint at the same point
    with pytest.raises(FrameError):
        parse_frame(_frame_of(one_point))


def _crouch(J):
    """Bend the knees and hips (sitting on the heels): joints move, bone lengths do not."""
    from app.skeleton.joints import KINECT_V1_JOINTS

    i = {n: k for k, n in enumerate(KINECT_V1_JOINTS)}
    C = J.copy()
    for side in ("Left", "Right"):
        ankle = C[i["Ankle" + side]]
        shank = np.linalg.norm(J[i["Knee" + side]] - J[i["Ankle" + side]])
        thigh = np.linalg.norm(J[i["Hip" + side]] - J[i["Knee" + side]])
        knee = ankle + shank * np.array([0.8, 0.0, 0.6])
        hip = knee + thigh * np.array([-0.9, 0.0, 0.436])
        C[i["Knee" + side]], C[i["Hip" + side]] = knee, hip
    drop = J[i["HipLeft"]][2] - C[i["HipLeft"]][2]
    for n in ("HipCenter", "Spine", "ShoulderCenter", "Head", "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
              "ShoulderRight", "ElbowRight", "WristRight", "HandRight"):
        C[i[n]] = J[i[n]] - [0.0, 0.0, drop]
    return C


def test_crouching_sitting_and_partially_tracked_people_are_not_rejected():
    J = standing_pose("kinect_v1", (1.5, 0.0, 0.0))
    C = _crouch(J)
    assert np.ptp(C[:, 2]) < 0.75 * np.ptp(J[:, 2])  # much less tall than standing
    assert body_height_m(C, np.full(20, 2), "kinect_v1") == pytest.approx(body_height_m(J, np.full(20, 2), "kinect_v1"))
    assert parse_frame(_frame_of(C)).bodies[0].id == 1
    # only the right arm tracked (the rest occluded), the hand close to the sensor
    from app.skeleton.joints import KINECT_V1_JOINTS

    state = np.zeros(20, int)
    for n in ("ShoulderRight", "ElbowRight", "WristRight", "HandRight"):
        state[KINECT_V1_JOINTS.index(n)] = 2
    assert body_height_m(J, state, "kinect_v1") is not None
    assert parse_frame(_frame_of(J, state))
    # one bone tracked, the rest inferred at a silly scale: not enough to judge -> accepted
    state = np.ones(20, int)
    state[KINECT_V1_JOINTS.index("ElbowRight")] = state[KINECT_V1_JOINTS.index("WristRight")] = 2
    assert body_height_m(J * 0.01, state, "kinect_v1") is None
    assert parse_frame(_frame_of(J * 0.01 + [1.5, 0, 1], state))


def test_body_size_rejects_are_counted_by_the_udp_source():
    sink, rc = Sink(), RejectCounter()
    src = UdpSource("127.0.0.1", 0, sink, rc, clock=Clock())
    try:
        bad = standing_frame(1.0)
        bad = SkeletonFrame(1.0, "kinect_v1", "mm", "robot", (Body(1, bad.bodies[0].joints, bad.bodies[0].state),))
        data = bad.to_json()
        import json

        _send_all(src.port, [json.dumps(data).encode()])
        _send_all(src.port, [_wire(2.0)])  # another sender: the bad frame cannot be superseded by it
        assert _turn(src) == 1
        got = sink.take(1)
        assert len(got) == 1 and got[0].t_s == 2.0
        assert rc.count("body_size") == 1 and rc.accepted == 1
    finally:
        src.stop()


# ------------------------------------------------------------------ accepted counter
def test_accepted_counts_every_delivered_frame():
    sink, rc = Sink(), RejectCounter()
    src = UdpSource("127.0.0.1", 0, sink, rc, max_rate_hz=None, clock=Clock())
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in range(5):
            tx.sendto(_wire(1.0 + k), ("127.0.0.1", src.port))
            assert _turn(src) == 1 and len(sink.take(1)) == 1
        assert rc.accepted == 5 == src.frames
    finally:
        tx.close()
        src.stop()


def test_accepted_counts_merge_across_processes():
    rc = RejectCounter()
    rc.accept(5)
    # EngineProcess shows the loop process's counter merged with the server process's (where
    # the sources count); merge_reject_json sums accepted too (it used to be dropped)
    child = {"accepted": 0, "rejected": 2, "by_reason": {"frame": 2}, "last_reason": "frame",
             "last_message": "child", "last_time_s": 10.0}
    local = rc.snapshot().to_json()
    rc2 = RejectCounter(clock=lambda: 20.0)
    rc2.reject("body_size", "local")
    m = merge_reject_json(child, local, rc2.snapshot().to_json(), {"by_reason": {"queue_full": 3}})
    assert m["accepted"] == 5 and m["rejected"] == 6
    assert m["by_reason"] == {"frame": 2, "body_size": 1, "queue_full": 3}
    assert m["last_message"] == "local" and m["last_time_s"] == 20.0


def test_high_volume_drops_do_not_hide_the_last_real_error():
    rc = RejectCounter(clock=lambda: 1.0)
    rc.reject("body_size", "a 2 mm person")
    rc.reject("superseded", remember=False, n=40)
    s = rc.snapshot()
    assert s.by_reason == {"body_size": 1, "superseded": 40} and s.last_message == "a 2 mm person"


def test_datagrams_the_kernel_dropped_are_counted_too():
    """A full socket buffer: the kernel drops datagrams the source never sees; on Linux their
    count is read from /proc/net/udp and counted as 'kernel' rejects."""
    import os

    if not os.path.exists("/proc/net/udp"):
        pytest.skip("no /proc/net/udp here")
    clock, sink, rc = Clock(), Sink(), RejectCounter()
    src = UdpSource("127.0.0.1", 0, sink, rc, clock=clock, max_datagram_hz=None, max_total_hz=None)
    try:
        src._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # the kernel's minimum: a few datagrams
        n = 200
        _send_all(src.port, [_wire(1.0 + k / 100) for k in range(n)])
        _turn(src)
        assert src.count_kernel_drops() > 0 and src.datagrams + src.kernel_drops == n
        assert src.kernel_drops > 0 and rc.count("kernel") == src.kernel_drops
        assert rc.accepted + rc.total + src.intake.pending == n  # every datagram sent accounted for
    finally:
        src.stop()


def test_datagram_budgets_per_sender_and_in_all():
    b = _Buckets(100.0, None)
    # a burst: 34 tokens banked per sender (two of the largest datagrams), then 100/s
    assert sum(b.take("a", 1, 0.0) for _ in range(50)) == 34
    assert b.take("a", 1, 0.005) is False and b.take("a", 1, 0.011) is True  # refilled 1 token per 10 ms
    # another sender has its own bucket; a 64 kB datagram costs 17 tokens
    assert b.take("b", 17, 0.011) and b.take("b", 17, 0.011) and not b.take("b", 17, 0.011)
    shared = _Buckets(None, 100.0)  # one bucket for all senders together
    assert sum(shared.take(("10.0.0.1", p), 1, 0.0) for p in range(50)) == 34
    assert not shared.take("c", 1, 0.0) and shared.take("c", 1, 0.011)
    assert _Buckets(None, None).take("x", 10**6, 0.0)


@pytest.mark.realtime
def test_osc_frames_of_one_body_are_latest_wins_at_the_max_rate():
    from pythonosc.udp_client import SimpleUDPClient

    from app.skeleton.joints import KINECT_V2_JOINTS

    pose = standing_pose("kinect_v2", (2.0, 0.0, -1.0))
    clock, sink, rc = Clock(), Sink(), RejectCounter()
    src = OscSource("127.0.0.1", 0, sink, rc, clock=clock, timeout_s=0.25).start()

    def body(bid, dx=0.0):
        for i, name in enumerate(KINECT_V2_JOINTS):
            c.send_message(f"/bodies/{bid}/joints/{name}", [*(pose[i] + [dx, 0, 0]).tolist(), "Tracked"])

    try:
        c = SimpleUDPClient("127.0.0.1", src.port)
        body(1)
        assert len(sink.take(1)) == 1  # the first frame: at once
        body(1, 0.01)
        body(1, 0.02)  # the clock does not move: these two wait, the second replaces the first
        assert _until(lambda: rc.count("superseded") == 1)
        body(2)  # another body set: its own slot, delivered at once
        got = sink.take(1)
        assert [b.id for b in got[0].bodies] == [2] and src.intake.pending == 1
        clock.t += 1.0 / 120.0
        got = sink.take(1)
        assert got[0].bodies[0].id == 1 and got[0].bodies[0].joints[0, 0] == pytest.approx(pose[0, 0] + 0.02)
        assert rc.accepted == 3 and rc.total == 1
    finally:
        src.stop()
