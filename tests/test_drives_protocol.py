"""The MCDC ASCII protocol (app.drives.protocol) against emulated drives on real pseudo-terminals."""

import time

import pytest

from app.drives.emulator import DriveEmulator, EmulatedDrive, PortSpec
from app.drives.protocol import (AnswerMode, BadAnswer, CommandNotAvailable, DriveTimeout, InvalidParameter, McdcDrive,
                                 McdcLine, OperationStatus, Overtemperature, PortLost, UnknownCommand, classify_error,
                                 decode_gst, format_command, open_port)


@pytest.fixture
def emu():
    e = DriveEmulator([PortSpec([EmulatedDrive(0, position_counts=1234)]),
                       PortSpec([EmulatedDrive(1), EmulatedDrive(2), EmulatedDrive(3)])]).start()
    ports = []
    e.open = lambda i, baud=115200: ports.append(open_port(e.ports[i].path, baud)) or ports[-1]
    yield e
    for p in ports:
        p.close()
    e.close()


def single(emu, mode=2, timeout_s=0.5):
    d = McdcDrive(emu.open(0), None, timeout_s, name="solo")
    d.connect(mode)
    return d


def test_queries_and_confirmations_in_answ2(emu):
    d = single(emu)
    assert d.answer_mode is AnswerMode.ANSW2
    assert d.node_address() == 0
    assert d.position() == 1234
    assert d.enable() == "OK"
    assert d.set_max_speed(2000) == "OK" and d.set_accel(300) == "OK" and d.set_decel(400) == "OK"
    assert d.load_absolute(-5000) == "OK"
    assert d.target_position() == -5000
    assert d.velocity_actual() == 0
    assert isinstance(d.current(), int)
    assert d.encoder_resolution() == 2048
    d.set_limits(-100_000, 200_000)
    assert d.activate_limits(True) == "OK"
    assert d.limits() == (-100_000, 200_000)
    st = d.status()
    assert isinstance(st, OperationStatus) and st.faults == []
    assert d.get_status()["enabled"] is True
    assert d.disable() == "OK"
    assert d.get_status()["enabled"] is False
    drv = emu.drive(0)
    assert (drv.sp_rpm, drv.ac, drv.dec, drv.limits_active) == (2000, 300, 400, True)


def test_answ1_sends_no_ok_and_reports_errors_late(emu):
    d = single(emu, mode=1)
    t = time.monotonic()
    assert d.enable() == ""  # no confirmation, no waiting
    assert time.monotonic() - t < 0.05
    assert d.position() == 1234  # queries still answer (and come after the EN)
    assert emu.drive(0).enabled
    d.command("LL", 0)  # invalid (LL needs a sign), silently sent ...
    with pytest.raises(InvalidParameter, match="'LL0'"):  # ... the error surfaces with the next command, blamed on it
        d.position()
    assert d.position() == 1234


def test_the_manuals_error_strings_raise_their_types_with_the_command(emu):
    d = single(emu)
    with pytest.raises(UnknownCommand, match="'XYZ'"):
        d.command("XYZ")
    with pytest.raises(InvalidParameter, match="'LA'"):
        d.command("LA")  # argument missing
    with pytest.raises(InvalidParameter, match="SP-5"):
        d.set_max_speed(-5)
    with pytest.raises(InvalidParameter):
        d.command("EN", 3)  # no argument allowed
    with pytest.raises(CommandNotAvailable):
        d.command("PROGSEQ")
    emu.drive(0).overtemperature = True
    with pytest.raises(Overtemperature, match="'EN'") as info:
        d.enable()
    assert info.value.answer == "Overtemperature!" and info.value.command == "EN"
    st = d.status()
    assert st.overtemperature and st.faults == ["overtemperature"] and st.raw & 0x80
    assert d.temperature() > 80


def test_node_addressing_on_a_shared_line(emu):
    ser = emu.open(1)
    drives = {n: McdcDrive(ser, n, 0.5) for n in (1, 2, 3)}
    assert all(d.line is drives[1].line for d in drives.values())  # one line, one buffer, one lock
    for n, d in drives.items():
        assert d.connect(2) == n
    assert drives[2].load_absolute(777) == "OK"
    assert [emu.drive(1, n).target for n in (1, 2, 3)] == [0, 777, 0]
    assert drives[3].position() == 0
    nobody = McdcDrive(ser, 7, 0.05)
    t = time.monotonic()
    with pytest.raises(DriveTimeout, match="'7POS'"):
        nobody.position()
    assert time.monotonic() - t < 0.3  # bounded, never blocks
    assert drives[1].position() == 0  # the line is still in step


@pytest.mark.realtime
def test_broadcast_reaches_every_drive_and_collides_when_they_all_answer(emu):
    ser = emu.open(1)
    drives = [McdcDrive(ser, n, 0.5) for n in (1, 2, 3)]
    for d in drives:
        d.connect(1)
        d.load_absolute(500 * d.node)
        d.enable()
    drives[0].line.broadcast("M")  # one M starts all three axes together
    t0 = time.monotonic()
    while [emu.drive(1, n).active_target for n in (1, 2, 3)] != [500, 1000, 1500] and time.monotonic() - t0 < 2.0:
        time.sleep(0.005)
    assert [emu.drive(1, n).active_target for n in (1, 2, 3)] == [500, 1000, 1500]
    everyone = McdcDrive(ser, None, 0.05)  # a query without node on a net: three answers at once
    with pytest.raises(DriveTimeout):
        everyone.position()
    t0 = time.monotonic()  # the jumble may come after the 50 ms on a stalled machine: wait for it
    while drives[0].line.noise_bytes == 0 and time.monotonic() - t0 < 2.0:
        drives[0].line.drain()
        time.sleep(0.005)
    assert drives[0].line.noise_bytes > 0
    assert drives[1].position() in range(0, 1001)


def test_a_mute_drive_times_out_quickly(emu):
    d = single(emu, timeout_s=0.05)
    emu.drive(0).mute = True
    for call in (d.position, d.enable):
        t = time.monotonic()
        with pytest.raises(DriveTimeout, match="within 50 ms"):
            call()
        assert time.monotonic() - t < 0.25
    emu.drive(0).mute = False
    assert d.position() == 1234


@pytest.mark.realtime
def test_noise_and_stray_lines_are_tolerated(emu):
    d = single(emu)
    emu.drive(0).garbage = True  # noise lines and noise bytes before every answer
    for k in range(30):
        assert d.load_absolute(k) == "OK"
        assert d.target_position() == k
    emu.drive(0).garbage = False
    emu.ports[0].send_noise(12)  # unterminated noise between commands
    emu.ports[0].send_noise(5, terminate=True)
    emu.ports[0].transmit(b"p\r\n")  # a stray asynchronous notification
    time.sleep(0.02)
    assert d.position() == 1234
    assert d.line.noise_bytes > 30
    assert d.line.async_lines >= 1


def test_batches_pipeline_one_drives_commands(emu):
    d = single(emu)
    d.enable()
    pend = d.line.start_batch([(d, "LA", 4321), (d, "M", None), (d, "TPOS", None)], 0.5)
    assert [d.finish(p) for p in pend] == ["OK", "OK", "4321"]


def test_connect_accepts_a_drive_already_in_answ2(emu):
    d = single(emu, mode=2)
    assert d.connect(2) == 0  # "OK" to ANSW2, then the node number
    assert d.connect(1) == 0  # back to ANSW1 ("OK" still sent while in ANSW2)
    assert d.enable() == ""


@pytest.mark.realtime
def test_a_vanished_port_raises_port_lost(emu):
    d = single(emu)
    assert d.position() == 1234
    emu.unplug(0)
    time.sleep(0.05)
    with pytest.raises(PortLost):
        d.position()


class ScriptedSerial:
    """A serial-like object without a file descriptor: answers from a script."""

    def __init__(self, answers=()):
        self.answers = list(answers)
        self.sent = []
        self._rx = bytearray()
        self.timeout = None  # a blocking port: the protocol must still not block

    def write(self, data):
        self.sent.append(bytes(data))
        if self.answers:
            self._rx += self.answers.pop(0)
        return len(data)

    @property
    def in_waiting(self):
        return len(self._rx)

    def read(self, n):
        out = bytes(self._rx[:n])
        del self._rx[:n]
        return out

    def fileno(self):
        raise OSError("no descriptor")


@pytest.mark.parametrize("answer, cls", [
    ("Unknown command", UnknownCommand), ("Unknown command!", UnknownCommand), ("Invalid parameter", InvalidParameter),
    ("Command not available!", CommandNotAvailable), ("Overtemperature \u2013 drive disabled", Overtemperature),
    ("Overtemperature!", Overtemperature),
])
def test_both_spellings_of_the_error_strings(answer, cls):
    ser = ScriptedSerial([answer.encode("utf-8") + b"\r\n"])
    d = McdcDrive(ser, 5, 0.05)
    with pytest.raises(cls, match="5EN"):
        d.enable()
    assert ser.sent == [b"5EN\r"]
    assert classify_error("OK") is None and classify_error("12345") is None


def test_no_answer_on_a_port_without_descriptor_times_out():
    d = McdcDrive(ScriptedSerial(), None, 0.03)
    t = time.monotonic()
    with pytest.raises(DriveTimeout):
        d.position()
    assert 0.025 < time.monotonic() - t < 0.2


def test_out_of_step_and_garbled_answers_are_bad_answers():
    with pytest.raises(BadAnswer, match="out of step"):
        McdcDrive(ScriptedSerial([b"OK\r\n"]), None, 0.05).position()
    with pytest.raises(BadAnswer, match="expected 'OK'"):
        McdcDrive(ScriptedSerial([b"12\r\n"]), None, 0.05).enable()
    with pytest.raises(BadAnswer, match="integer"):
        McdcDrive(ScriptedSerial([b"12a4\r\n"]), None, 0.05).position()
    # an asynchronous "p" before the answer is skipped, noise bytes are stripped
    d = McdcDrive(ScriptedSerial([b"p\r\n\xff\x00-42\r\n"]), 3, 0.05)
    assert d.position() == -42 and d.line.async_lines == 1


def test_frames_and_status_decoding():
    assert format_command(None, "la", -12) == "LA-12"
    assert format_command(12, "POS") == "12POS"
    with pytest.raises(ValueError):
        format_command(300, "POS")
    with pytest.raises(ValueError):
        format_command(None, "L A")
    st = OperationStatus.decode((1 << 4) | (1 << 7) | (1 << 16) | (0b101 << 8))
    assert st.current_limiting and st.overtemperature and st.position_attained and st.inputs == 0b101
    assert st.faults == ["overtemperature"] and not st.deviation_error
    g = decode_gst("1001100")
    assert g["position_control"] and g["enabled"] and g["target_reached"] and not g["velocity_from_analog_or_pwm"]
    with pytest.raises(ValueError):
        decode_gst("10x")
    assert McdcLine.of(ScriptedSerial()) is not None


def test_a_host_stall_during_a_write_that_went_through_is_not_a_timeout(emu, monkeypatch):
    """pyserial checks its write timeout after the bytes went out: a host thread descheduled for
    longer than the write timeout right there got a "write timeout" for a command the drive had
    received (an arming refused, a drive_timeout stop). The line writes the descriptor itself."""
    import serial.serialutil

    d = single(emu)
    assert d.line.port.write_timeout == 0.1
    stalled = [0.0]

    def monotonic():  # every look at pyserial's clock comes 0.5 s later: a host that keeps stalling
        stalled[0] += 0.5
        return time.monotonic() + stalled[0]

    monkeypatch.setattr(serial.serialutil.Timeout, "TIME", staticmethod(monotonic))
    with pytest.raises(serial.serialutil.SerialTimeoutException):
        d.line.port.write(b"GN\r")  # pyserial itself: a timeout although the bytes went out ...
    assert d.line.read_line(time.monotonic() + 2.0, "GN") == "0"  # ... and the drive got them
    assert d.enable() == "OK" and d.position() == 1234  # through the line: written, confirmed
