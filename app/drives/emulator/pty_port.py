"""One emulated RS-232 port: a pseudo-terminal (raw mode) and the drives wired to it.

Open :attr:`EmulatedPort.path` with pyserial as if it were the drive's port. Bytes take
``10 / baud`` s each way when ``char_delay``; a host that opened the port at another baud gets
noise, as a real drive would give it; several drives answering at once collide; a ``garbage``
drive wraps its answers in noise; :meth:`EmulatedPort.close` is the port vanishing.
"""

from __future__ import annotations

import os
import random
import termios
import time
import tty
from collections import deque

from app.drives.emulator.interpreter import interpret
from app.drives.emulator.model import EmulatedDrive
from app.drives.emulator.scheduler import Scheduler
from app.drives.protocol.framing import BITS_PER_BYTE, NOISE_BYTES, answer_bytes, parse_command


class EmulatedPort:
    """One pseudo-terminal and the drives wired to it. The scheduler's I/O thread serves it;
    ``log`` gets every command line's :class:`~.interpreter.LogEntry`."""

    def __init__(self, index: int, drives: list[EmulatedDrive], baud: int, scheduler: Scheduler, log, char_delay: bool):
        self.index = index
        self.drives = drives
        self.baud = int(baud)
        self.char_delay = char_delay
        self.scheduler = scheduler
        self._log = log
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.check_line_speed = True
        self.unplugged = False
        self._rx = bytearray()
        self._async: deque = deque()
        self._rx_wire_t = 0.0  # when the last received byte is off the wire
        self._tx_wire_t = 0.0  # when the last sent byte is off the wire
        for d in drives:
            d.port = self
            d.baud = self.baud

    @property
    def char_time_s(self) -> float:
        return BITS_PER_BYTE / self.baud

    def _host_speed_ok(self) -> bool:
        if not self.check_line_speed:
            return True
        try:
            speed = termios.tcgetattr(self.slave)[5]
        except termios.error:
            return True
        want = getattr(termios, f"B{self.baud}", None)
        return want is None or speed == want

    def write_now(self, data: bytes):
        if self.unplugged or not data:
            return
        try:
            os.write(self.master, data)
        except OSError:
            pass

    def transmit(self, data: bytes):
        """Send towards the host, at the line speed when ``char_delay``."""
        if not self.char_delay:
            self.write_now(data)
            return
        now = time.monotonic()
        self._tx_wire_t = max(now, self._tx_wire_t) + len(data) * self.char_time_s
        self.scheduler.at(self._tx_wire_t, self.write_now, data)

    def send_async(self, drive: EmulatedDrive, text: str):
        """Queue an asynchronous notification (called from the physics thread)."""
        self._async.append(text.encode() + b"\r\n")
        self.scheduler.wake()

    def send_noise(self, n: int = 8, terminate: bool = False):
        """Inject ``n`` bytes of line noise (optionally ended by CR LF) towards the host."""
        self.transmit(bytes(random.choice(NOISE_BYTES) for _ in range(n)) + (b"\r\n" if terminate else b""))

    def on_readable(self):
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return
        if not data:
            return
        now = time.monotonic()
        if not self._host_speed_ok():  # the host opened the port at another baud: noise both ways
            self._rx.clear()
            self.send_noise(max(1, len(data) // 2))
            return
        self._rx += data
        while b"\r" in self._rx:
            i = self._rx.index(b"\r")
            raw = bytes(self._rx[:i])
            del self._rx[: i + 1]
            if self.char_delay:  # executed once its last bit is on the wire
                self._rx_wire_t = max(now, self._rx_wire_t) + (len(raw) + 1) * self.char_time_s
                self.scheduler.at(self._rx_wire_t, self.handle, raw)
            else:
                self.handle(raw)

    def flush_async(self):
        while self._async:
            self.transmit(self._async.popleft())

    def handle(self, raw: bytes):
        """Execute one received command line and send the answer(s)."""
        frame = parse_command(raw)
        if frame is None or self.unplugged:
            return
        with self.scheduler.lock:
            self.scheduler.advance(time.monotonic())  # the motors are where they are now when the command lands
            answers, entry = interpret(self.drives, frame, self.index)
            self._log(entry)
        if not answers:
            return
        if len(answers) > 1:  # several drives talk at once: the host receives a jumble
            streams = [answer_bytes(a) for _, a in answers]
            out = bytearray()
            for i in range(max(map(len, streams))):
                mix = 0
                for st in streams:
                    if i < len(st):
                        mix |= st[i]
                out.append(mix | 0x80)
            self.transmit(bytes(out) + b"\r\n")
            return
        d, ans = answers[0]
        payload = answer_bytes(ans)
        if d.garbage:
            noise = bytes(random.choice(NOISE_BYTES) for _ in range(random.randint(1, 6)))
            payload = bytes(random.choice(NOISE_BYTES) for _ in range(3)) + b"\r\n" + noise + payload
        self.transmit(payload)

    def close(self):
        self.unplugged = True
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
