"""One RS-232 line to the drives: :func:`open_port` and :class:`McdcLine`, the port shared by every
drive on it (one lock, one receive buffer, byte counters).

Nothing here blocks forever: every read has a deadline and every write a write timeout
(:func:`open_port`). The drives do not echo, so nothing is stripped but the line terminators,
XON/XOFF and non-printable stray bytes (line noise), which are counted.
"""

from __future__ import annotations

import os
import select
import threading
import time
import weakref
from dataclasses import dataclass

from app.drives.protocol.errors import DriveTimeout, PortLost
from app.drives.protocol.framing import answer_kind, clean_line, command_bytes, format_command, is_printable
from app.errors import RiskspaceError

try:  # pyserial is a declared dependency; the protocol also runs over any serial-like object
    import serial as _serial
except ImportError:  # pragma: no cover
    _serial = None


def open_port(path: str, baud: int, *, xonxoff: bool = True, write_timeout_s: float = 0.1):
    """Open an RS-232 port the way the drives expect it: 8N1 at ``baud``, XON/XOFF (manual §3.6),
    non-blocking reads (deadlines are ours), a write timeout, exclusive access."""
    if _serial is None:  # pragma: no cover
        raise RiskspaceError("pyserial is not installed: pip install pyserial")
    return _serial.Serial(path, baudrate=baud, bytesize=8, parity="N", stopbits=1, timeout=0,
                          write_timeout=write_timeout_s, xonxoff=xonxoff, rtscts=False, exclusive=True)


@dataclass
class Pending:
    """A command sent and not yet answered (see :meth:`.drive.McdcDrive.start`)."""

    text: str
    kind: str  # "value" | "ok" | "none" | "save" | "raw"
    deadline: float


class McdcLine:
    """One RS-232 port and everything on it: a lock (one transaction at a time), the receive
    buffer, byte counters. :meth:`of` returns the one line object of a port, so drives created
    on the same serial object share it."""

    _lines: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
    _lines_lock = threading.Lock()

    def __init__(self, port, name: str | None = None, clock=time.monotonic):
        self.port = port
        self.name = name or str(getattr(port, "port", None) or getattr(port, "name", None) or "serial")
        self.clock = clock  # answer deadlines are on this clock (injectable: tests hold or advance it)
        self.lock = threading.RLock()
        self._buf = bytearray()
        try:
            self._fd = port.fileno()
        except Exception:  # noqa: BLE001 - serial-likes without a file descriptor are polled
            self._fd = None
        self._nonblocking = False  # pyserial opens ports O_NONBLOCK: then writes go straight to the descriptor
        if self._fd is not None:
            try:
                import fcntl

                self._nonblocking = bool(fcntl.fcntl(self._fd, fcntl.F_GETFL) & os.O_NONBLOCK)
            except (ImportError, OSError, ValueError):
                pass
        self.tx_bytes = 0
        self.rx_bytes = 0
        self.noise_bytes = 0  # non-printable bytes dropped
        self.stray_lines = 0  # complete lines nobody asked for
        self.async_lines = 0  # "p", "v", "r" notifications
        self.last_stray: str | None = None
        self.last_unconfirmed: str | None = None  # the last command sent without an answer due (ANSW0/1)

    @classmethod
    def of(cls, port) -> "McdcLine":
        if isinstance(port, McdcLine):
            return port
        with cls._lines_lock:
            try:
                line = cls._lines.get(port)
            except TypeError:  # not weak-referenceable: no sharing across calls
                return cls(port)
            if line is None:
                line = cls(port)
                cls._lines[port] = line
            return line

    # -- raw I/O
    def write(self, data: bytes, what: str):
        """All of ``data``, or DriveTimeout when the port does not take it within its write
        timeout. On a non-blocking descriptor the timeout counts only while bytes are left: a
        host thread descheduled in the middle of a write that went through is not a timeout
        (pyserial's own write raises one then)."""
        if self._nonblocking:
            self._write_fd(data, what)
            return
        try:
            n = self.port.write(data)
            flush = getattr(self.port, "flush", None)
            if flush is not None and self._fd is None:
                flush()
        except Exception as exc:  # noqa: BLE001
            if _serial is not None and isinstance(exc, _serial.SerialTimeoutException):
                raise DriveTimeout(f"{self.name}: writing {what!r} timed out (XOFF held, or the port is stuck)",
                                   command=what, port=self.name) from exc
            if isinstance(exc, OSError):
                raise PortLost(f"{self.name}: port failed writing {what!r}: {exc}", command=what, port=self.name) from exc
            raise
        if n is not None and n != len(data):
            raise DriveTimeout(f"{self.name}: only {n} of {len(data)} bytes of {what!r} written", command=what, port=self.name)
        self.tx_bytes += len(data)

    def _write_fd(self, data: bytes, what: str):
        view = memoryview(data)
        limit = getattr(self.port, "write_timeout", None)
        deadline = time.monotonic() + (0.1 if limit is None else float(limit))
        while True:
            try:
                n = os.write(self._fd, view)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                raise PortLost(f"{self.name}: port failed writing {what!r}: {exc}", command=what, port=self.name) from exc
            self.tx_bytes += n
            view = view[n:]
            if not len(view):
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise DriveTimeout(f"{self.name}: writing {what!r} timed out (XOFF held, or the port is stuck): "
                                   f"{len(view)} of {len(data)} bytes not taken", command=what, port=self.name)
            try:
                select.select([], [self._fd], [], left)
            except (OSError, ValueError) as exc:
                raise PortLost(f"{self.name}: port failed writing {what!r}: {exc}", command=what, port=self.name) from exc

    def write_nowait(self, data: bytes, what: str) -> int:
        """Write without waiting: returns how many bytes the port took now (fewer than
        ``len(data)`` only when its output buffer is full, e.g. XOFF held). The stop writes V0 to
        every port this way, so that no port can delay another."""
        if not self._nonblocking:
            self.write(data, what)
            return len(data)
        try:
            n = os.write(self._fd, data)  # pyserial opens the port O_NONBLOCK
        except BlockingIOError:
            n = 0
        except OSError as exc:
            raise PortLost(f"{self.name}: port failed writing {what!r}: {exc}", command=what, port=self.name) from exc
        self.tx_bytes += n
        return n

    def fileno(self) -> int | None:
        return self._fd

    def poll_lines(self) -> list[str]:
        """Complete non-empty lines received so far, without waiting (a partial line stays
        buffered; noise is dropped and counted)."""
        while self._read_available(0.0):
            pass
        out = []
        line = self._pop_line()
        while line is not None:
            if line:
                out.append(line)
            line = self._pop_line()
        return out

    def _read_available(self, wait_s: float) -> bool:
        """Move what the port has into the buffer, waiting up to ``wait_s`` for the first byte."""
        port = self.port
        try:
            n = port.in_waiting
            if not n:
                if wait_s <= 0:
                    return False
                if self._fd is not None:
                    r, _, _ = select.select([self._fd], [], [], wait_s)
                    if not r:
                        return False
                else:  # no descriptor to wait on: poll
                    time.sleep(min(wait_s, 0.0005))
                n = port.in_waiting
                if not n and self._fd is None:
                    return False
            # readable with nothing waiting is a hang-up: read() reports it (pyserial raises)
            data = port.read(max(1, n))
        except Exception as exc:  # noqa: BLE001
            if isinstance(exc, OSError) or (_serial is not None and isinstance(exc, _serial.SerialException)):
                raise PortLost(f"{self.name}: port failed while reading: {exc}", port=self.name) from exc
            raise
        if data:
            self.rx_bytes += len(data)
            self._buf += data
            return True
        return False

    def _pop_line(self) -> str | None:
        """The next complete line (terminated by LF, CR stripped), cleaned of noise; '' for a line
        that was only noise; None if no complete line is buffered."""
        i = self._buf.find(b"\n")
        if i < 0:
            return None
        raw = bytes(self._buf[:i])
        del self._buf[: i + 1]
        text, noise = clean_line(raw)
        self.noise_bytes += noise
        return text

    def read_line(self, deadline: float, what: str) -> str:
        """The next non-empty, non-noise line before ``deadline`` (on :attr:`clock`)."""
        while True:
            line = self._pop_line()
            while line is not None:
                if line:
                    return line
                line = self._pop_line()
            remaining = deadline - self.clock()
            if remaining <= 0 and self._read_available(0.0):
                continue  # it had arrived while this thread was not running: not a timeout
            if remaining <= 0:
                partial = bytes(b for b in self._buf if is_printable(b)).decode("ascii")
                tail = f" (partial {partial!r})" if partial else ""
                raise DriveTimeout(f"{self.name}: no answer to {what!r} within the timeout{tail}",
                                   command=what, answer=partial or None, port=self.name)
            # another clock than the real one (tests) may be held or run fast: look at it often
            self._read_available(remaining if self.clock is time.monotonic else min(remaining, 0.002))

    def drain(self) -> list[str]:
        """Everything received but not asked for (non-blocking): complete lines are returned,
        noise and incomplete fragments are dropped. Called before each command."""
        lines = self.poll_lines()
        if self._buf:  # an unterminated fragment before our command: stray bytes
            self.noise_bytes += len(self._buf)
            self._buf.clear()
        return lines

    def start_batch(self, items, timeout_s: float) -> list:
        """Send several commands in one write: ``items`` are ``(drive, cmd, arg)`` with ``drive``
        an :class:`McdcDrive` on this line or None for a broadcast. Returns one :class:`Pending`
        per item (None for broadcasts) for :meth:`McdcDrive.finish`, in order. Pipelining is safe
        only while at most one drive on the line has answers in flight (answers of one drive come
        in order; two drives answering at once collide)."""
        texts, pendings = [], []
        for drive, cmd, arg in items:
            text = format_command(None if drive is None else drive.node, cmd, arg)
            texts.append(text)
            pendings.append(None if drive is None else Pending(text, answer_kind(cmd, drive.answer_mode), 0.0))
        first = next((d for d, _, _ in items if d is not None), None)
        with self.lock:
            stray = self.drain()
            if first is not None:
                first._check_stray(stray, texts[0])
            self.write(command_bytes(*texts), " ".join(texts))
            deadline = self.clock() + timeout_s
            silent = [t for t, p in zip(texts, pendings) if p is None or p.kind == "none"]
            if silent:
                self.last_unconfirmed = silent[-1]
        for p in pendings:
            if p is not None:
                p.deadline = deadline
        return pendings

    def broadcast(self, cmd: str, arg: int | None = None) -> str:
        """Send a command without node number: every drive on the line executes it. Use only
        when the drives do not confirm (ANSW0/1): with ANSW2 all of them answer at once."""
        text = format_command(None, cmd, arg)
        with self.lock:
            self.write(command_bytes(text), text)
        return text

    def stats(self) -> dict:
        return {"port": self.name, "tx_bytes": self.tx_bytes, "rx_bytes": self.rx_bytes, "noise_bytes": self.noise_bytes,
                "stray_lines": self.stray_lines, "async_lines": self.async_lines, "last_stray": self.last_stray}
