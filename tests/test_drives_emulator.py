"""The MCDC drive emulator (app.drives.emulator): parser, motion profile, limits, faults, timing, CLI."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.drives.config import DrivesConfig
from app.drives.emulator import DriveEmulator, EmulatedDrive, PortSpec
from app.drives.protocol import DriveTimeout, McdcDrive, open_port

pytestmark = pytest.mark.realtime  # real sockets, threads, ptys or a browser: run apart (.ci/run)

ENC = 2048


def raw_exchange(ser, text: bytes, lines: int = 1, timeout: float = 2.0) -> bytes:
    """Send raw bytes, return what comes back once ``lines`` lines arrived (``lines=0``: what
    arrived within 0.1 s)."""
    ser.reset_input_buffer()
    ser.write(text)
    out = b""
    t0 = time.monotonic()
    while time.monotonic() - t0 < (0.1 if lines == 0 else timeout):
        out += ser.read(ser.in_waiting)
        if lines and out.count(b"\n") >= lines:
            break
        time.sleep(0.002)
    return out


@pytest.fixture
def one():
    """One drive (ANSW2) alone on a port, and a McdcDrive talking to it."""
    e = DriveEmulator([PortSpec([EmulatedDrive(0, encres=ENC)])]).start()
    ser = open_port(e.ports[0].path, 115200)
    d = McdcDrive(ser, None, 0.5)
    d.connect(2)
    yield e, e.drive(0), d, ser
    ser.close()
    e.close()


def sample_until(pred, timeout, every=0.002):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return time.monotonic() - t0
        time.sleep(every)
    return None


def test_parser_case_spaces_nodes_and_errors():
    e = DriveEmulator([PortSpec([EmulatedDrive(4), EmulatedDrive(5)])]).start()
    ser = open_port(e.ports[0].path, 115200)
    try:
        assert raw_exchange(ser, b"4 answ 2\r5ANSW2\r", lines=2) == b"OK\r\nOK\r\n"
        assert raw_exchange(ser, b"4 la -250\r") == b"OK\r\n"
        assert e.drive(0, 4).target == -250 and e.drive(0, 5).target == 0
        assert raw_exchange(ser, b"5tpos\r") == b"0\r\n"
        assert raw_exchange(ser, b"4FOO\r") == b"Unknown command!\r\n"
        assert raw_exchange(ser, b"4LA12x\r") == b"Invalid parameter!\r\n"
        assert raw_exchange(ser, b"4EN5\r") == b"Invalid parameter!\r\n"
        assert raw_exchange(ser, b"4ANSW7\r") == b"Invalid parameter!\r\n"
        assert raw_exchange(ser, b"4PROGSEQ\r") == b"Command not available!\r\n"
        assert raw_exchange(ser, b"9POS\r", lines=0) == b""  # no drive 9 on this line: silence
        assert raw_exchange(ser, b"4EEPSAV\r") == b"EEPROM writing done\r\n"
        log = list(e.log)
        assert [x.text for x in log[:3]] == ["4 answ 2", "5ANSW2", "4 la -250"]
        assert log[2].node == 4 and log[2].cmd == "LA" and log[2].arg == -250 and log[2].answers == ("OK",)
        assert all(a.t <= b.t for a, b in zip(log, log[1:]))
        assert log[-2].drives == () and log[-2].node == 9
    finally:
        ser.close()
        e.close()


def test_trapezoidal_profile_reaches_the_target_at_the_set_speed_and_accel(one):
    e, drv, d, _ = one
    d.set_max_speed(3000)  # rpm -> 102400 counts/s
    d.set_accel(500)  # 1/s^2 -> 1.024e6 counts/s^2
    d.set_decel(500)
    d.enable()
    target = 60_000
    vmax, acc = 3000 / 60 * ENC, 500 * ENC
    t_expected = target / vmax + vmax / acc  # trapezoid with equal ramps
    drv.trace = []  # (t, counts, counts/s) on the physics thread's clock: immune to when this thread runs
    d.load_absolute(target)
    d.move()
    assert sample_until(lambda: drv.position_attained, 3.0) is not None and drv.position_counts == target
    assert drv.arrived_t - drv.command_t == pytest.approx(t_expected, rel=0.05)
    tr = [x for x in drv.trace if x[0] >= drv.command_t]
    assert max(v for _, _, v in tr) == pytest.approx(vmax, rel=0.01)
    ramp = [(t, v) for t, _, v in tr if 0.2 * vmax < v < 0.8 * vmax and t < drv.command_t + t_expected / 2]
    (t1, v1), (t2, v2) = ramp[0], ramp[-1]
    assert (v2 - v1) / (t2 - t1) == pytest.approx(acc, rel=0.05)
    down = [(t, v) for t, _, v in tr if 0.2 * vmax < v < 0.8 * vmax and t > drv.command_t + t_expected / 2]
    (t1, v1), (t2, v2) = down[0], down[-1]
    assert (v1 - v2) / (t2 - t1) == pytest.approx(acc, rel=0.05)  # DEC = AC here
    assert d.status().position_attained
    d.load_absolute(0)  # retargeted: back again
    d.move()
    assert sample_until(lambda: drv.position_attained and drv.position_counts == 0, 3.0) is not None


def test_velocity_mode_and_v0_stop_with_dec(one):
    e, drv, d, _ = one
    d.set_accel(2000)
    d.set_decel(400)
    d.enable()
    d.velocity(1200)
    assert sample_until(lambda: abs(drv.velocity_rpm - 1200) < 1, 1.0) is not None
    assert d.velocity_actual() == 1200
    drv.trace = []
    d.velocity(0)
    assert sample_until(lambda: drv.vel == 0.0, 1.0) is not None
    t_rest = next(t for t, _, v in drv.trace if t >= drv.command_t and v == 0.0)
    assert t_rest - drv.command_t == pytest.approx(1200 / 60 / 400, abs=0.005)  # (20 rev/s) / (400 rev/s^2) = 50 ms
    assert d.velocity_actual() == 0


def test_position_limits(one):
    e, drv, d, _ = one
    d.set_max_speed(6000)
    d.set_accel(5000)
    d.set_decel(5000)
    d.enable()
    d.set_limits(-1000, 5000)
    d.activate_limits(True)
    d.load_absolute(20_000)
    d.move()
    assert sample_until(lambda: drv.position_attained, 1.0) is not None
    assert drv.position_counts == 5000
    d.velocity(-3000)  # velocity mode stops at the lower limit too
    assert sample_until(lambda: drv.position_counts == -1000 and drv.vel == 0.0, 1.0) is not None
    d.activate_limits(False)
    d.load_absolute(20_000)
    d.move()
    assert sample_until(lambda: drv.position_attained, 2.0) is not None and drv.position_counts == 20_000


def test_current_limit_slows_the_acceleration(one):
    e, drv, d, _ = one
    d.set_max_speed(3000)
    d.set_accel(1000)
    d.enable()

    def spin_up():
        drv.trace = []
        d.velocity(3000)
        assert sample_until(lambda: drv.velocity_rpm >= 2990, 3.0) is not None
        t_cmd = drv.command_t
        t = next(t for t, _, v in drv.trace if t >= t_cmd and v * 60 / ENC >= 2990)
        d.velocity(0)
        assert sample_until(lambda: drv.vel == 0.0, 1.0) is not None
        return t - t_cmd

    free = spin_up()
    assert free == pytest.approx(3000 / 60 / 1000, rel=0.1)  # 50 rev/s at 1000 rev/s^2
    d.set_peak_current(600)
    seen = []
    drv.trace = []
    d.velocity(3000)
    assert sample_until(lambda: seen.append((drv.current_limiting, drv.current_ma)) or drv.velocity_rpm >= 2990, 3.0) is not None
    slow = next(t for t, _, v in drv.trace if t >= drv.command_t and v * 60 / ENC >= 2990) - drv.command_t
    assert any(lim for lim, _ in seen) and max(ma for _, ma in seen) <= 600 + 1
    assert int(d.command("OST")) & (1 << 4) or any(lim for lim, _ in seen)
    assert slow > 1.5 * free
    d.velocity(0)


def test_overtemperature_injection(one):
    e, drv, d, ser = one
    d.enable()
    drv.overtemperature = True
    assert raw_exchange(ser, b"EN\r") == b"Overtemperature!\r\n"
    assert raw_exchange(ser, b"LA10\r") == b"Overtemperature!\r\n"
    assert int(raw_exchange(ser, b"OST\r")) & (1 << 7)
    assert raw_exchange(ser, b"TEM\r") == b"95\r\n"
    assert d.get_status()["enabled"] is False  # power stage off
    drv.overtemperature = False
    assert d.enable() == "OK"


def test_notify_position_sends_p_asynchronously(one):
    e, drv, d, ser = one
    d.connect(1)
    d.enable()
    d.load_absolute(3000)
    d.notify_position()
    d.move()
    assert sample_until(lambda: drv.position_attained, 2.0) is not None
    got = b""
    t0 = time.monotonic()
    while b"\n" not in got and time.monotonic() - t0 < 2.0:
        got += ser.read(ser.in_waiting)
        time.sleep(0.002)
    assert got == b"p\r\n"


def test_character_delay_at_the_line_speed():
    e = DriveEmulator([PortSpec([EmulatedDrive(0)], baud=9600)], char_delay=True).start()
    ser = open_port(e.ports[0].path, 9600)
    try:
        d = McdcDrive(ser, None, 0.5)
        d.connect(1)
        t = time.monotonic()
        assert d.position() == 0  # "POS\r" (4) + "0\r\n" (3) = 7 bytes at 960 bytes/s
        assert time.monotonic() - t >= 7 / 960 * 0.9
    finally:
        ser.close()
        e.close()


def test_a_host_at_the_wrong_baud_gets_noise():
    e = DriveEmulator([PortSpec([EmulatedDrive(0)], baud=115200)]).start()
    ser = open_port(e.ports[0].path, 9600)
    try:
        d = McdcDrive(ser, None, 0.05)
        with pytest.raises(DriveTimeout):
            d.position()
        d.line.drain()
        assert d.line.noise_bytes > 0
    finally:
        ser.close()
        e.close()


def test_for_joints_layout_and_matching_config():
    e = DriveEmulator.for_joints(drives_per_port=3, q0_rad=[0.1, 0.2, 0.3, -0.1, -0.2, -0.3])
    try:
        assert len(e.ports) == 2 and [d.address for d in e.ports[1].drives] == [1, 2, 3]
        cfg = DrivesConfig.from_dict(e.config_dict())
        assert [d.node for d in cfg.drives] == [1, 2, 3, 1, 2, 3]
        assert {d.port for d in cfg.drives} == set(e.paths)
        for d in cfg.drives:
            assert cfg.by_joint(d.joint).rad(e.drive(d.joint).position_counts) == pytest.approx(e.joint_rad(d.joint), abs=1e-9)
        assert e.joint_rad("elbow") == pytest.approx(-0.1, abs=1e-4)
    finally:
        e.close()


def test_drives_emulator_entry_point_writes_a_drives_file_and_stops_on_ctrl_c(tmp_path: Path):
    out = tmp_path / "drives.toml"
    code = "import sys; from app.drives.emulator import emulator_main; sys.exit(emulator_main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, "--out", str(out), "--no-char-delay"], cwd=Path(__file__).parents[1],
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}, stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(200):
            if out.exists() and out.stat().st_size > 0:
                break
            time.sleep(0.05)
        cfg = DrivesConfig.load(out)  # valid, and fits the bandwidth (checked by the streamer)
        assert len(cfg.drives) == 6 and all(os.path.exists(d.port) for d in cfg.drives)
        ser = open_port(cfg.drives[3].port, cfg.drives[3].baud)
        assert McdcDrive(ser, None, 1.0).connect(2) == 0
        ser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=5)
    assert proc.returncode == 0
    assert "elbow" in stdout and cfg.drives[0].port in stdout and "Ctrl-C" in stdout
