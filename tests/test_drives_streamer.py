"""Drives file, bandwidth check and the guarded 200 Hz DriveStreamer against emulated drives."""

import json
import math
import threading
import time

import numpy as np
import pytest

from app.drives.bandwidth import check_bandwidth
from app.drives.config import DrivesConfig
from app.drives.emulator import DriveEmulator
from app.drives.streamer import DriveArmError, DriveStreamer
from app.errors import ConfigError, ParamError, RiskspaceError
from app.robot.dh import load_dh

pytestmark = pytest.mark.realtime  # real sockets, threads, ptys or a browser: run apart (.ci/run)

JOINTS = [j.name for j in load_dh().joints]
Q_MIN = np.array([j.q_min_rad for j in load_dh().joints])
Q_MAX = np.array([j.q_max_rad for j in load_dh().joints])


class FakeEngine:
    """robot_state / sync_to with a scripted q(t) = q_sync + fn(t - t_sync); a 1 kHz tick.

    ``step_ms=None``: the tick follows the wall clock (q is evaluated at the tick's time, as an
    engine publishes it). ``step_ms=5``: every robot_state() call advances the engine by 5 ms
    (a deterministic engine clock, independent of how late the streamer runs)."""

    def __init__(self, fn=None, step_ms=None):
        self.t0 = time.monotonic()
        self.q_sync = np.zeros(6)
        self.t_sync = 0.0  # engine time [s] of the last sync
        self.fn = fn or (lambda t: np.zeros(6))
        self.syncs = []
        self.frozen_tick = None
        self.stale = False
        self.step_ms = step_ms
        self._tick = 0
        self.lock = threading.Lock()

    def _now_tick(self):
        if self.step_ms is None:
            return int((time.monotonic() - self.t0) * 1000)
        self._tick += int(self.step_ms)
        return self._tick

    def robot_state(self):
        with self.lock:
            tick = self._now_tick() if self.frozen_tick is None else self.frozen_tick
            q = self.q_sync + self.fn(tick * 1e-3 - self.t_sync)
        return {"tick": tick, "t_s": tick * 1e-3, "q": q, "qd": np.zeros(6), "stale_braking": self.stale, "seq": 2 * tick}

    def engine_time(self):
        with self.lock:
            return (self._tick if self.step_ms is not None else int((time.monotonic() - self.t0) * 1000)) * 1e-3

    def sync_to(self, q_rad):
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (6,) or np.any(q < Q_MIN) or np.any(q > Q_MAX):
            raise ParamError("q_rad", "outside the joint limits")
        t = self.engine_time()
        with self.lock:
            self.syncs.append((time.monotonic(), q.copy()))
            self.q_sync, self.t_sync = q.copy(), t
        return {"tick": 0, "q": q.tolist()}

    def freeze(self):
        self.frozen_tick = self.robot_state()["tick"]


class TestClock:
    """An injectable clock for the streamer (and its answer timeouts): monotonic time that can be
    frozen (``set_rate(0)``), advanced, or run fast (``set_rate(100)``)."""

    __test__ = False

    def __init__(self):
        self._lock = threading.Lock()
        self._real0 = self._base = time.monotonic()
        self.rate = 1.0

    def _now(self):
        return self._base + self.rate * (time.monotonic() - self._real0)

    def __call__(self):
        with self._lock:
            return self._now()

    def set_rate(self, rate):
        with self._lock:
            self._base, self._real0, self.rate = self._now(), time.monotonic(), float(rate)

    def advance(self, dt):
        with self._lock:
            self._base += dt


def make(joints=("shoulder_yaw", "elbow"), q0=None, stream=None, fn=None, drives_per_port=1, clock=None, step_ms=None,
         **drive_kw):
    q0_full = np.zeros(6) if q0 is None else np.asarray(q0, float)
    emu = DriveEmulator.for_joints(list(joints), drives_per_port=drives_per_port,
                                   q0_rad=[q0_full[JOINTS.index(j)] for j in joints]).start()
    kw = {"max_following_error_rad": 0.3, "peak_current_ma": 5000, "cont_current_ma": 2000, **drive_kw}
    # this shared 2-CPU machine stalls whole processes for up to ~120 ms: tests that are not about
    # timeouts give the answers 300 ms, so only the interlock under test trips
    stream = {"answer_timeout_ms": 300.0, **(stream or {})}
    cfg = DrivesConfig.from_dict(emu.config_dict(stream={k: v for k, v in stream.items() if v is not None}, **kw))
    eng = FakeEngine(fn, step_ms=step_ms)
    return emu, eng, DriveStreamer(cfg, eng, clock or time.monotonic)


@pytest.fixture
def rig(request):
    made = []

    def _make(*a, **kw):
        emu, eng, s = make(*a, **kw)
        made.append((emu, s))
        return emu, eng, s

    yield _make
    for emu, s in made:
        s.shutdown("test over")
        emu.close()


def wait_for(pred, timeout=3.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.005)
    return False


def assert_safe_stop(emu, joint, after=None):
    """V0 then DI for ``joint`` in the emulator's log, and no LA after the V0."""
    log = emu.entries(joint, since=after)
    v0 = [i for i, e in enumerate(log) if e.cmd == "V" and e.arg == 0]
    assert v0, f"no V0 for {joint}"
    di = [i for i, e in enumerate(log) if e.cmd == "DI" and i > v0[0]]
    assert di, f"no DI after V0 for {joint}"
    assert not [e for e in log[v0[0]:] if e.cmd in ("LA", "M")], f"{joint} got motion commands after V0"
    return log[v0[0]].t, log[di[0]].t


def base(**kw):
    d = {"joint": "elbow", "port": "/dev/ttyUSB0", "baud": 115200, "encres": 2048, "gear_ratio": 66.0}
    d.update(kw)
    return d


# ------------------------------------------------------------------------------------ drives file
def test_conversions_and_defaults():
    cfg = DrivesConfig.from_dict({"drive": [base(offset_counts=1000, sign=-1, joint=3)]})
    d = cfg.drives[0]
    assert d.joint == "elbow" and d.joint_index == 3 and d.node is None
    assert d.counts_per_rad == pytest.approx(2048 * 66 / (2 * math.pi))
    assert d.counts(0.0) == 1000 and d.counts(0.1) == round(1000 - 0.1 * d.counts_per_rad)
    assert d.rad(d.counts(0.7)) == pytest.approx(0.7, abs=1 / d.counts_per_rad)
    assert d.rpm(1.0) == pytest.approx(1.0 * 66 * 60 / (2 * math.pi))  # rad/s x gear x 60 / 2 pi
    assert d.rad_s(d.rpm(2.5)) == pytest.approx(2.5)
    assert d.motor_accel(2 * math.pi / 66) == pytest.approx(1.0)  # one motor rev/s^2
    assert (d.min_rad, d.max_rad, d.max_speed_rad_s) == (-2.44, 2.44, 3.5)  # the robot's own limits by default
    lo, hi = d.limit_counts
    assert lo < 0 < hi and lo == d.counts(2.44)  # sign -1 swaps them
    assert d.sp_rpm == math.ceil(d.rpm(3.5)) and d.disable_on_stop
    alt = DrivesConfig.from_dict({"drive": [{"joint": "elbow", "port": "p", "baud": 9600, "counts_per_rad": 5000.0, "encres": 1024}]})
    assert alt.drives[0].gear_ratio == pytest.approx(5000 * 2 * math.pi / 1024)
    assert cfg.stream.period_s == 0.005 and cfg.stream.answer_mode == 2


@pytest.mark.parametrize("drive, stream, exc, where", [
    (base(joint="knee"), None, ParamError, "drive[0].joint"),
    (base(joint=7), None, ParamError, "drive[0].joint"),
    (base(baud=10000), None, ParamError, "drive[0].baud"),
    (base(node=0), None, ParamError, "drive[0].node"),
    (base(sign=2), None, ParamError, "drive[0].sign"),
    (base(max_rad=3.0), None, ParamError, "drive[0].max_rad"),
    (base(min_rad=-2.5), None, ParamError, "drive[0].min_rad"),
    (base(min_rad=1.0, max_rad=0.5), None, ParamError, "drive[0].min_rad"),
    (base(max_speed_rad_s=-1), None, ParamError, "drive[0].max_speed_rad_s"),
    (base(encres=None, gear_ratio=None), None, ParamError, "drive[0].counts_per_rad"),
    ({"joint": "elbow", "port": "p", "baud": 9600, "counts_per_rad": 100.0}, None, ParamError, "drive[0].encres"),
    (base(counts_per_rad=1.0), None, ParamError, "drive[0].counts_per_rad"),
    (base(offset_counts=10**6), None, ParamError, "drive[0].offset_counts"),
    (base(peak_current_ma=1000, cont_current_ma=2000), None, ParamError, "drive[0].cont_current_ma"),
    (base(max_following_error_rad=0.001), None, ParamError, "drive[0].max_following_error_rad"),
    (base(disable_on_stop="yes"), None, ParamError, "drive[0].disable_on_stop"),
    (base(colour="red"), None, ConfigError, "colour"),
    (base(), {"answer_mode": 0}, ParamError, "stream.answer_mode"),
    (base(), {"period_ms": 0.1}, ParamError, "stream.period_ms"),
    (base(), {"readback_hz": 500}, ParamError, "stream.readback_hz"),
    (base(), {"verbose": True}, ConfigError, "verbose"),
])
def test_validation_names_the_field(drive, stream, exc, where):
    drive = {k: v for k, v in drive.items() if v is not None}
    data = {"drive": [drive]} | ({"stream": stream} if stream else {})
    with pytest.raises(exc) as info:
        DrivesConfig.from_dict(data)
    assert where in str(info.value)
    if exc is ParamError:
        assert info.value.field.startswith(where.split(" ")[0])


def test_validation_across_drives():
    two = lambda a, b: {"drive": [base(**a), base(**b)]}  # noqa: E731
    with pytest.raises(ParamError, match="already driven"):
        DrivesConfig.from_dict(two({}, {}))
    with pytest.raises(ParamError, match="one rate per line"):
        DrivesConfig.from_dict(two({"node": 1}, {"joint": "wrist_roll", "node": 2, "baud": 57600}))
    with pytest.raises(ParamError, match="needs its node number"):
        DrivesConfig.from_dict(two({"node": 1}, {"joint": "wrist_roll"}))
    with pytest.raises(ParamError, match="node 1 .* taken"):
        DrivesConfig.from_dict(two({"node": 1}, {"joint": "wrist_roll", "node": 1}))
    with pytest.raises(ConfigError, match="no \\[\\[drive\\]\\]"):
        DrivesConfig.from_dict({})
    with pytest.raises(ConfigError, match="unknown top-level"):
        DrivesConfig.from_dict({"drives": []})


def test_from_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        DriveStreamer.from_file(tmp_path / "missing.toml", FakeEngine())
    bad = tmp_path / "bad.toml"
    bad.write_text("[[drive]\njoint=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        DriveStreamer.from_file(bad, FakeEngine())
    good = tmp_path / "drives.toml"
    good.write_text('[[drive]]\njoint = "elbow"\nport = "/dev/null"\nbaud = 115200\nencres = 2048\ngear_ratio = 66.0\n')
    s = DriveStreamer.from_file(good, FakeEngine())
    st = s.status()
    assert st["configured"] and not st["armed"] and st["file"] == str(good) and st["bandwidth"]["ok"]
    assert "shoulder_yaw" in st["unconfigured_joints"]
    json.dumps(st)


# ------------------------------------------------------------------------------------ bandwidth
def six(port_of, baud, mode=2, nodes=True):
    drives = [{"joint": n, "port": port_of(i), "baud": baud, "encres": 2048, "gear_ratio": 66.0}
              | ({"node": i + 1} if nodes else {}) for i, n in enumerate(JOINTS)]
    return DrivesConfig.from_dict({"drive": drives, "stream": {"answer_mode": mode}})


def test_six_axes_on_one_9600_baud_line_are_refused():
    cfg = six(lambda i: "/dev/ttyS0", 9600)
    rep = check_bandwidth(cfg)
    (p,) = rep.ports
    # per drive: "1LA-61956\r" (10) + "OK\r\n" (4) + "1M\r" (3) + "OK\r\n" (4) = 21 bytes; one "1POS\r" + "-61956\r\n" = 13
    assert (p.command_bytes, p.answer_bytes, p.readback_bytes, p.worst_cycle_bytes) == (78, 48, 13, 139)
    assert p.line_time_ms == pytest.approx(139 * 10 / 9600 * 1e3) and p.line_time_ms > 100
    assert not p.ok and p.required_baud == math.ceil(139 * 10 / 0.004) and p.fastest_fitting_rate is None
    with pytest.raises(ConfigError) as info:
        DriveStreamer(cfg, FakeEngine())
    msg = str(info.value)
    for text in ("/dev/ttyS0 at 9600 baud", "6 drive(s)", "139 bytes", "needs >= 347500 baud", "one port per drive at 115200"):
        assert text in msg
    with pytest.raises(ConfigError):  # silent LA + broadcast M does not save it either
        DriveStreamer(six(lambda i: "/dev/ttyS0", 9600, mode=1), FakeEngine())


def test_wirings_that_hold_200_hz():
    one_each = check_bandwidth(six(lambda i: f"/dev/ttyUSB{i}", 115200, nodes=False))
    assert one_each.ok and all(p.worst_cycle_bytes == 31 and p.utilisation < 0.6 for p in one_each.ports)
    assert not check_bandwidth(six(lambda i: f"/dev/ttyUSB{i}", 38400, nodes=False)).ok
    assert not check_bandwidth(six(lambda i: f"/dev/ttyUSB{i // 2}", 115200)).ok  # 2 per line, ANSW2
    three = check_bandwidth(six(lambda i: f"/dev/ttyUSB{i // 3}", 115200, mode=1))  # 3 per line, silent LA + one M
    # 3 x "1LA-61956\r" (10) + "M\r" (2) + "1POS\r" + "-61956\r\n" (13) = 45 bytes = 3.9 ms of 4.0
    assert three.ok and all(p.worst_cycle_bytes == 45 and p.line_time_ms == pytest.approx(3.906, abs=1e-3) for p in three.ports)


# ------------------------------------------------------------------------------------ arming
def test_arming_sequence(rig):
    q0 = [0.3, 0, 0, -0.5, 0, 0]
    emu, eng, s = rig(q0=q0)
    t_before = time.monotonic()
    st = s.arm()
    assert st["armed"] and st["state"] == "armed"
    assert len(eng.syncs) == 1
    t_sync, q_sync = eng.syncs[0]
    cpr = 2048 * 66 / (2 * math.pi)
    assert q_sync == pytest.approx(np.array(q0), abs=1 / cpr)  # the measured pose, unconfigured joints from the engine
    for joint in ("shoulder_yaw", "elbow"):
        log = [e for e in emu.entries(joint, since=t_before)]
        cmds = [e.cmd for e in log]
        first = {c: cmds.index(c) for c in set(cmds)}
        assert all(e.answers for e in log if e.cmd not in ("LA", "M"))  # every arming command was answered
        assert first["ANSW"] < first["GNODEADR"] < first["OST"] < first["POS"]
        assert log[cmds.index("POS")].t < t_sync < log[cmds.index("LL")].t  # positions read, then sync, then limits
        loads = [c for c in cmds[cmds.index("LL"):cmds.index("EN")] if c not in ("GNL", "GPL", "GSP", "GAC", "GDEC")]
        assert loads == ["LL", "LL", "APL", "SP", "AC", "DEC", "LPC", "LCC", "LA"]
        en = log[cmds.index("EN")]
        assert en.answers == ("OK",)
        d = emu.drive(joint)
        c = s.config.by_joint(joint)
        assert (d.lower_limit, d.upper_limit) == c.limit_counts and d.limits_active
        assert (d.sp_rpm, d.ac, d.dec, d.peak_current_ma, d.cont_current_ma) == (c.sp_rpm, c.ac_per_s2, c.dec_per_s2, 5000, 2000)
    ens = [e.t for j in ("shoulder_yaw", "elbow") for e in emu.entries(j, "EN", since=t_before)]
    others = [e.t for j in ("shoulder_yaw", "elbow") for e in emu.entries(j, since=t_before) if e.t < min(ens)]
    assert ens and max(others) < min(ens)  # EN last, for every drive
    with pytest.raises(DriveArmError, match="already armed"):
        s.arm()
    json.dumps(s.status())


def test_arming_refusals(rig, tmp_path):
    with pytest.raises(DriveArmError, match="no drives configured"):
        DriveStreamer(None, FakeEngine()).arm()
    assert DriveStreamer(None, FakeEngine()).status()["configured"] is False

    emu, eng, s = rig()
    emu.drive("elbow").overtemperature = True
    with pytest.raises(DriveArmError, match=r"elbow .*overtemperature"):
        s.arm()
    assert not emu.entries("elbow", "EN") and not eng.syncs and not s.status()["armed"]
    emu.drive("elbow").overtemperature = False

    emu.drive("shoulder_yaw").mute = True
    with pytest.raises(DriveArmError, match=r"shoulder_yaw \(/dev/pts/\d+\) does not answer"):
        s.arm()
    emu.drive("shoulder_yaw").mute = False

    eng.freeze()
    with pytest.raises(DriveArmError, match="not advancing"):
        s.arm()
    eng.frozen_tick = None

    emu.drive("elbow").pos = 2.6 * s.config.by_joint("elbow").counts_per_rad
    with pytest.raises(DriveArmError, match=r"elbow .* outside its limits"):
        s.arm()
    emu.drive("elbow").pos = 0.0
    assert s.status()["last_error"]["kind"] == "arm_refused"
    assert s.arm()["armed"]  # all clear: it arms


# ------------------------------------------------------------------------------------ streaming
def test_streams_at_200_hz_and_publishes_the_period(rig):
    emu, eng, s = rig(joints=JOINTS, fn=lambda t: 0.3 * np.sin(2 * np.pi * 0.5 * t) * np.ones(6))
    t0 = time.monotonic()
    s.arm()
    time.sleep(2.5)
    st = s.status()

    def per_second(joint, cmd):
        """Commands in the best 1 s window (this shared machine stalls now and then; the streamer
        skips the missed cycles rather than bursting them, so a stall lowers a window's count)."""
        ts = np.array([e.t for e in emu.entries(joint, cmd, since=t0 + 0.2)])
        starts = ts[ts <= ts[-1] - 1.0]
        return max(int(np.searchsorted(ts, a + 1.0) - np.searchsorted(ts, a)) for a in starts)

    for joint in JOINTS:
        assert 180 <= per_second(joint, "LA") <= 220, joint
        assert 180 <= per_second(joint, "M") <= 220, joint
    p = st["period"]
    assert p["samples"] > 300 and 4.5 < p["p50_ms"] < 5.5 and p["mean_ms"] < 6.0
    assert st["jitter"]["p50_ms"] < 2.0
    assert st["commands_sent"]["LA"] >= 6 * 400 and st["commands_sent"]["POS"] > 0
    for j in st["joints"]:
        assert j["measured_rad"] is not None and abs(j["following_error_rad"]) < 0.1
    json.dumps(st)
    st = s.disarm()
    for joint, j in zip(JOINTS, st["joints"]):
        assert_safe_stop(emu, joint)
        assert j["measured_rad"] == pytest.approx(emu.joint_rad(joint), abs=2e-4)  # read back at rest


def test_a_jump_becomes_a_ramp_at_the_speed_limit(rig):
    # the engine's clock advances 5 ms per robot_state(): the ramp is exact however late the stream runs
    emu, eng, s = rig(fn=lambda t: np.array([0, 0, 0, 1.0 if t >= 0.1 else 0.0, 0, 0]), max_speed_rad_s=2.0, step_ms=5)
    t_arm = time.monotonic()
    s.arm()
    assert wait_for(lambda: abs(s.status()["joints"][1]["commanded_rad"] - 1.0) < 1e-9, 3.0), s.status()["last_stop"]
    cfg = s.config.by_joint("elbow")
    # the status says "commanded" once the LA is written; the emulator logs it when it has read it
    assert wait_for(lambda: [e.arg for e in emu.entries("elbow", "LA", since=t_arm)][-1:] == [cfg.counts(1.0)], 3.0)
    las = [e.arg for e in emu.entries("elbow", "LA", since=t_arm)]
    steps = np.diff(las)
    assert steps.max() <= cfg.max_speed_rad_s * 0.005 * cfg.counts_per_rad + 1  # never more than v_max x 5 ms
    moving = int((steps > 0).sum())
    assert moving == pytest.approx(1.0 / (2.0 * 0.005), abs=1)  # 100 cycles: a ramp at 2 rad/s
    assert las[-1] == cfg.counts(1.0)
    st = s.status()
    elbow = st["joints"][1]
    assert 99 <= elbow["clipped_steps"] <= 100 and st["clipped_steps"] == elbow["clipped_steps"]  # every cut step counted
    assert st["joints"][0]["clipped_steps"] == 0
    assert wait_for(lambda: abs(emu.joint_rad("elbow") - 1.0) < 1e-3, 2.0)  # the drive followed it


# ------------------------------------------------------------------------------------ interlocks
def armed_rig(rig, **kw):
    emu, eng, s = rig(**kw)
    s.arm()
    time.sleep(0.15)
    return emu, eng, s


def stopped(s, kind, timeout=3.0):
    assert wait_for(lambda: s.status()["state"] == "disarmed" and s.status()["last_stop"] is not None, timeout), s.status()["state"]
    st = s.status()
    assert st["last_stop"]["kind"] == kind, st["last_stop"]
    assert not st["armed"]
    return st


def no_rearm(emu, s, joint="elbow"):
    time.sleep(0.2)
    t = time.monotonic()
    time.sleep(0.2)
    assert not emu.entries(joint, "LA", since=t) and s.status()["state"] == "disarmed"


@pytest.mark.parametrize("how", ["disarm", "estop"])
def test_disarm_and_estop(rig, how):
    emu, eng, s = armed_rig(rig)
    st = getattr(s, how)()
    assert st["last_stop"]["kind"] == how and st["state"] == "disarmed"
    for joint in ("shoulder_yaw", "elbow"):
        assert_safe_stop(emu, joint)
        assert st["last_stop"]["stop_report"][joint] == {"V0": "ok", "rest": True, "DI": "ok"}
        assert not emu.drive(joint).enabled
    no_rearm(emu, s)
    assert s.arm()["armed"]  # a new arm() streams again
    assert wait_for(lambda: emu.entries("elbow", "LA", since=time.monotonic() - 0.05), 1.0)


def test_estop_when_not_armed_still_stops_the_drives(rig):
    emu, eng, s = rig()
    emu.drive("elbow").enabled = True
    st = s.estop()
    assert st["last_stop"]["kind"] == "estop" and "not armed" in st["last_stop"]["message"]
    assert_safe_stop(emu, "elbow")
    assert not emu.drive("elbow").enabled


def test_loop_stall_stops(rig):
    emu, eng, s = armed_rig(rig)
    t = time.monotonic()
    eng.freeze()
    st = stopped(s, "loop_stall")
    assert "unchanged" in st["last_stop"]["message"] and st["last_stop"]["t"] - t < 1.0
    for joint in ("shoulder_yaw", "elbow"):
        assert_safe_stop(emu, joint)
    no_rearm(emu, s)


def test_a_drive_not_answering_stops(rig):
    emu, eng, s = armed_rig(rig)
    emu.drive("elbow").mute = True
    st = stopped(s, "drive_timeout")
    assert st["last_stop"]["joint"] == "elbow" and "no answer" in st["last_stop"]["message"]
    assert_safe_stop(emu, "shoulder_yaw")
    assert_safe_stop(emu, "elbow")  # commands still reach it (only its answers are lost)
    assert st["last_stop"]["stop_report"]["elbow"]["V0"].startswith("not confirmed")
    no_rearm(emu, s)


def test_a_drive_error_answer_stops(rig):
    emu, eng, s = armed_rig(rig)
    emu.drive("shoulder_yaw").overtemperature = True
    st = stopped(s, "drive_error")
    assert st["last_stop"]["joint"] == "shoulder_yaw" and "Overtemperature" in st["last_stop"]["message"]
    assert_safe_stop(emu, "elbow")
    no_rearm(emu, s)


def test_a_following_error_stops(rig):
    emu, eng, s = armed_rig(rig, fn=lambda t: np.array([0, 0, 0, min(1.0, 2.0 * t), 0, 0]), max_following_error_rad=0.1)
    emu.drive("elbow").blocked = True  # the motor cannot turn
    st = stopped(s, "following_error")
    assert st["last_stop"]["joint"] == "elbow" and "following error" in st["last_stop"]["message"]
    for joint in ("shoulder_yaw", "elbow"):
        assert_safe_stop(emu, joint)
    no_rearm(emu, s)


def test_a_vanished_port_stops(rig):
    emu, eng, s = armed_rig(rig)
    emu.unplug(emu.joints["elbow"].port)
    st = stopped(s, "port_lost")
    assert st["last_stop"]["port"] == s.config.by_joint("elbow").port
    assert_safe_stop(emu, "shoulder_yaw")  # the other port still gets V0 and DI
    assert st["last_stop"]["stop_report"]["elbow"]["V0"] == "port lost"
    assert st["last_stop"]["stop_report"]["shoulder_yaw"] == {"V0": "ok", "rest": True, "DI": "ok"}
    no_rearm(emu, s, "shoulder_yaw")


def test_a_stale_skeleton_stops_after_the_grace_time(rig):
    emu, eng, s = armed_rig(rig, stream={"stale_grace_s": 0.3})
    eng.stale = True
    time.sleep(0.15)
    eng.stale = False  # a short gap is tolerated
    time.sleep(0.3)
    assert s.status()["armed"]
    t = time.monotonic()
    eng.stale = True
    st = stopped(s, "skeleton_stale")
    assert 0.3 <= st["last_stop"]["t"] - t < 1.5
    assert_safe_stop(emu, "elbow")
    no_rearm(emu, s)


def test_shutdown_stops_and_refuses_arming(rig):
    emu, eng, s = armed_rig(rig)
    st = s.shutdown("process exiting")
    assert st["state"] == "shut down" and st["last_stop"]["kind"] == "shutdown"
    assert st["last_stop"]["message"] == "process exiting"
    assert_safe_stop(emu, "elbow")
    with pytest.raises(RiskspaceError, match="shut down"):
        s.arm()


def test_disable_on_stop_false_keeps_the_drive_enabled(rig):
    emu, eng, s = armed_rig(rig, disable_on_stop=False)
    st = s.disarm()
    assert st["last_stop"]["stop_report"]["elbow"]["DI"].startswith("kept enabled")
    assert emu.drive("elbow").enabled and emu.entries("elbow", "V")[-1].arg == 0


def test_silent_la_and_one_broadcast_m_per_shared_line(rig):
    emu, eng, s = rig(joints=JOINTS, drives_per_port=3, stream={"answer_mode": 1},
                      fn=lambda t: 0.2 * np.sin(2 * np.pi * t) * np.ones(6))
    t_arm = time.monotonic()
    s.arm()
    time.sleep(0.8)
    st = s.disarm()
    assert st["last_stop"]["kind"] == "disarm"
    cycles = st["cycles"]
    assert cycles >= 40  # (counted, not timed: the checks below hold for any pace)
    for port in range(2):  # exactly one broadcast M per cycle and line
        ms = [e for e in emu.log if e.port == port and e.cmd == "M" and e.t >= t_arm]
        assert all(e.node is None and len(e.drives) == 3 for e in ms)
        assert len(ms) == cycles
    la = emu.entries("wrist_pitch", "LA", since=t_arm)  # the arming's LA, then one silent LA per drive and cycle
    assert len(la) == cycles + 1 and all(e.answers == () for e in la)
    for joint in JOINTS:
        assert_safe_stop(emu, joint)
