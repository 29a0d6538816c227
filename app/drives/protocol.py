"""The FAULHABER Motion Control ASCII protocol (MCDC 3006 S, MCBL/MCDC 300x RS) over RS-232.

Frame (FAULHABER "Communication and Function Manual", §2.3.2 and §5)::

    host -> drive   [node]COMMAND[argument]<CR>       e.g. b"3LA-12000\\r", b"POS\\r"
    drive -> host   answer<CR><LF>                    e.g. b"98956\\r\\n", b"OK\\r\\n"

* The node number is optional; it is needed only when several drives share one interface (an
  RS-232 "net"). A command **without** a node goes to every drive on the line (a broadcast).
  Spaces are ignored and upper/lower case is not distinguished.
* Query commands (POS, GN, OST, ...) always answer one line. Set/motion commands answer only in
  answer mode ``ANSW2`` ("OK" when executed); errors answer one of the manual's strings
  ("Unknown command", "Invalid parameter", "Command not available", "Overtemperature - drive
  disabled"; older firmware adds a "!"). Asynchronous notifications (``NP`` -> "p") may arrive
  at any time when the answer mode allows them.
* 8 data bits, no parity, 1 stop bit; XON/XOFF "must be used for rapid command sequences".

:class:`McdcLine` is one serial port (shared by every drive on it: one lock, one receive
buffer); :class:`McdcDrive` is one drive (node) on a line. Nothing here blocks forever: every
read has a deadline and every write a write timeout (:func:`open_port`). The drives do not echo,
so nothing is stripped but the line terminators, XON/XOFF and non-printable stray bytes (line
noise), which are counted. Units are the drive's own: positions in encoder counts (increments,
ENCRES per motor revolution), speeds in motor rpm, accelerations in 1/s^2, currents in mA.
"""

from __future__ import annotations

import os
import re
import select
import threading
import time
import weakref
from dataclasses import asdict, dataclass
from enum import IntEnum

from app.errors import RiskspaceError

try:  # pyserial is a declared dependency; the protocol also runs over any serial-like object
    import serial as _serial
except ImportError:  # pragma: no cover
    _serial = None

BITS_PER_BYTE = 10  # 8N1: start bit + 8 data bits + stop bit
BAUD_RATES = (600, 1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)  # manual §3.6
DEFAULT_BAUD = 9600  # factory setting
XON, XOFF = 0x11, 0x13


class AnswerMode(IntEnum):
    """``ANSW`` answer mode. Confirmed: with ANSW2 every successfully executed command answers
    "OK". Assumed (manual text not found verbatim): ANSW0 suppresses asynchronous responses,
    ANSW1 allows them; neither confirms set/motion commands; queries always answer."""

    ANSW0 = 0
    ANSW1 = 1
    ANSW2 = 2


# ---------------------------------------------------------------------------------------- errors
class DriveError(RiskspaceError):
    """A drive answered an error, garbage, nothing, or its port failed. ``command`` is the text
    sent (``"3LA1200"``), ``answer`` what came back (None: nothing)."""

    def __init__(self, message: str, *, command: str | None = None, answer: str | None = None,
                 port: str | None = None, node: int | None = None, drive: str | None = None):
        super().__init__(message)
        self.command, self.answer, self.port, self.node, self.drive = command, answer, port, node, drive


class DriveTimeout(DriveError):
    """No (complete) answer within the timeout, or a write that could not leave the host."""


class PortLost(DriveError):
    """The serial port failed (OSError: unplugged USB adapter, closed pseudo-terminal...)."""


class BadAnswer(DriveError):
    """An answer that is not what the command returns (garbled line, out-of-step answer)."""


class UnknownCommand(DriveError):
    """Manual: "Unknown command"."""


class InvalidParameter(DriveError):
    """Manual: "Invalid parameter"."""


class CommandNotAvailable(DriveError):
    """Manual: "Command not available"."""


class Overtemperature(DriveError):
    """Manual: "Overtemperature - drive disabled"."""


class FlashDefect(DriveError):
    """Manual: EEPSAV answers "Flash defect" when saving failed."""


# lower-case prefixes of the manual's error strings (with or without a trailing "!")
ERROR_ANSWERS: tuple[tuple[str, type[DriveError]], ...] = (
    ("unknown command", UnknownCommand),
    ("invalid parameter", InvalidParameter),
    ("command not available", CommandNotAvailable),
    ("overtemperature", Overtemperature),
    ("flash defect", FlashDefect),
)
# asynchronous notifications: NP -> "p" (position reached), NV -> "v" (assumed), NE -> "r" (error)
ASYNC_ANSWERS = frozenset({"p", "v", "r"})
OK = "OK"
EEPROM_DONE = "EEPROM writing done"

# commands that always answer a value line (manual §5.2 / §5.5 query commands)
QUERY_COMMANDS = frozenset({
    "POS", "TPOS", "GV", "GN", "GU", "GRU", "GCL", "GRC", "TEM", "OST", "GST", "GFS", "GAST", "SWS",
    "GTYP", "GSER", "VER", "GNODEADR", "GENCRES", "GSP", "GAC", "GDEC", "GPL", "GNL", "GCC", "GPC",
    "GADV", "GMOD", "GANSW", "GBAUD",
})
SAVE_COMMANDS = frozenset({"EEPSAV", "SAVE"})
_INT_RE = re.compile(r"[-+]?\d+")
_CMD_RE = re.compile(r"[A-Za-z]+")


def classify_error(text: str) -> type[DriveError] | None:
    """The :class:`DriveError` subclass for one of the manual's error strings, else None."""
    t = text.strip().lower()
    for prefix, cls in ERROR_ANSWERS:
        if t.startswith(prefix):
            return cls
    return None


def format_command(node: int | None, cmd: str, arg: int | None = None) -> str:
    """``[node]CMD[arg]`` without the <CR> (the text logged and put in error messages)."""
    if not _CMD_RE.fullmatch(cmd):
        raise ValueError(f"command must be letters only, got {cmd!r}")
    if node is not None and not 0 <= int(node) <= 255:
        raise ValueError(f"node must be 0..255, got {node!r}")
    head = "" if node is None else str(int(node))
    tail = "" if arg is None else str(int(arg))
    return f"{head}{cmd.upper()}{tail}"


def open_port(path: str, baud: int, *, xonxoff: bool = True, write_timeout_s: float = 0.1):
    """Open an RS-232 port the way the drives expect it: 8N1 at ``baud``, XON/XOFF (manual §3.6),
    non-blocking reads (deadlines are ours), a write timeout, exclusive access."""
    if _serial is None:  # pragma: no cover
        raise RiskspaceError("pyserial is not installed: pip install pyserial")
    return _serial.Serial(path, baudrate=baud, bytesize=8, parity="N", stopbits=1, timeout=0,
                          write_timeout=write_timeout_s, xonxoff=xonxoff, rtscts=False, exclusive=True)


# ------------------------------------------------------------------------------------------ line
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
        clean = bytes(b for b in raw if 0x20 <= b <= 0x7E)
        self.noise_bytes += sum(1 for b in raw if not (0x20 <= b <= 0x7E) and b not in (0x0D, XON, XOFF))
        return clean.decode("ascii").strip()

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
                partial = bytes(b for b in self._buf if 0x20 <= b <= 0x7E).decode("ascii")
                tail = f" (partial {partial!r})" if partial else ""
                raise DriveTimeout(f"{self.name}: no answer to {what!r} within the timeout{tail}",
                                   command=what, answer=partial or None, port=self.name)
            # another clock than the real one (tests) may be held or run fast: look at it often
            self._read_available(remaining if self.clock is time.monotonic else min(remaining, 0.002))

    def drain(self) -> list[str]:
        """Everything received but not asked for (non-blocking): complete lines are returned,
        noise and incomplete fragments are dropped. Called before each command."""
        while self._read_available(0.0):
            pass
        lines = []
        line = self._pop_line()
        while line is not None:
            if line:
                lines.append(line)
            line = self._pop_line()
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
            pendings.append(None if drive is None else Pending(text, drive._answer_kind(cmd), 0.0))
        first = next((d for d, _, _ in items if d is not None), None)
        with self.lock:
            stray = self.drain()
            if first is not None:
                first._check_stray(stray, texts[0])
            self.write(b"".join(t.encode("ascii") + b"\r" for t in texts), " ".join(texts))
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
            self.write(text.encode("ascii") + b"\r", text)
        return text

    def stats(self) -> dict:
        return {"port": self.name, "tx_bytes": self.tx_bytes, "rx_bytes": self.rx_bytes, "noise_bytes": self.noise_bytes,
                "stray_lines": self.stray_lines, "async_lines": self.async_lines, "last_stray": self.last_stray}


# ------------------------------------------------------------------------------------ status bits
@dataclass(frozen=True)
class OperationStatus:
    """``OST`` (manual §5.5, binary coded, LSB = bit 0)."""

    raw: int
    homing_running: bool  # bit 0
    program_running: bool  # bit 1
    program_delay: bool  # bit 2
    program_notify: bool  # bit 3
    current_limiting: bool  # bit 4
    deviation_error: bool  # bit 5
    overvoltage: bool  # bit 6
    overtemperature: bool  # bit 7
    inputs: int  # bits 8..12: status inputs 1..5
    position_attained: bool  # bit 16

    FAULT_BITS = ("deviation_error", "overvoltage", "overtemperature")

    @classmethod
    def decode(cls, raw: int) -> "OperationStatus":
        b = lambda i: bool(raw >> i & 1)  # noqa: E731
        return cls(raw, b(0), b(1), b(2), b(3), b(4), b(5), b(6), b(7), (raw >> 8) & 0x1F, b(16))

    @property
    def faults(self) -> list[str]:
        """The set bits that forbid streaming (current limiting is a warning, not a fault)."""
        return [name for name in self.FAULT_BITS if getattr(self, name)]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["faults"] = self.faults
        return d


def decode_gst(text: str) -> dict:
    """``GST``: 7 characters '0'/'1', left to right (manual §5.2)."""
    s = text.strip()
    if len(s) < 7 or set(s[:7]) - {"0", "1"}:
        raise ValueError(f"GST answer {text!r} is not 7 binary digits")
    f = [c == "1" for c in s[:7]]
    return {"position_control": f[0], "velocity_from_analog_or_pwm": f[1], "velocity_from_pwm": f[2], "enabled": f[3],
            "target_reached": f[4], "limit_switch_positive_edge": f[5], "limit_switch_high": f[6]}


# ----------------------------------------------------------------------------------------- drive
@dataclass
class Pending:
    """A command sent and not yet answered (see :meth:`McdcDrive.start`)."""

    text: str
    kind: str  # "value" | "ok" | "none" | "save" | "raw"
    deadline: float


class McdcDrive:
    """One MCDC drive (``node``) on an RS-232 line.

    ``port`` is a ``serial.Serial``-like object (write/read/in_waiting) or an :class:`McdcLine`;
    drives created on the same port share one line. ``node`` None sends commands without node
    number: only for a drive alone on its port. ``answer_mode`` is what the drive is set to (see
    :meth:`connect`); it decides whether set/motion commands wait for "OK".
    """

    def __init__(self, port, node: int | None = None, timeout_s: float = 0.05,
                 answer_mode: AnswerMode | int = AnswerMode.ANSW2, name: str | None = None):
        if node is not None and not 0 <= int(node) <= 255:
            raise ValueError(f"node must be None or 0..255, got {node!r}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.line = McdcLine.of(port)
        self.node = None if node is None else int(node)
        self.timeout_s = float(timeout_s)
        self.answer_mode = AnswerMode(answer_mode)
        self.name = name or (f"node {self.node}" if self.node is not None else "drive")

    def __repr__(self):
        return f"McdcDrive({self.line.name!r}, node={self.node}, {self.answer_mode.name})"

    def _where(self) -> str:
        node = f" node {self.node}" if self.node is not None else ""
        return f"{self.name} ({self.line.name}{node})"

    def _err(self, cls, message: str, text: str, answer: str | None = None):
        return cls(f"{self._where()}: {message}", command=text, answer=answer, port=self.line.name, node=self.node, drive=self.name)

    # -- transactions
    def _answer_kind(self, cmd: str) -> str:
        c = cmd.upper()
        if c in QUERY_COMMANDS:
            return "value"
        if c in SAVE_COMMANDS:
            return "save"
        return "ok" if self.answer_mode == AnswerMode.ANSW2 else "none"

    def _suspect(self) -> str:
        u = self.line.last_unconfirmed
        return f", probably to the unconfirmed {u!r}" if u else ""

    def _check_stray(self, lines: list[str], before: str):
        for line in lines:
            cls = classify_error(line)
            if cls is not None:
                raise self._err(cls, f"error answer {line!r} arrived unasked before {before!r} (an earlier command failed"
                                f"{self._suspect()})", before, line)
            if line in ASYNC_ANSWERS:
                self.line.async_lines += 1
            else:
                self.line.stray_lines += 1
                self.line.last_stray = line

    def start(self, cmd: str, arg: int | None = None, timeout_s: float | None = None) -> Pending:
        """Send ``[node]CMD[arg]<CR>`` after dropping stray input (an unasked error answer
        raises: it reports an earlier command). :meth:`finish` reads the answer. Splitting the
        two lets one thread keep several ports busy at once."""
        text = format_command(self.node, cmd, arg)
        kind = self._answer_kind(cmd)
        with self.line.lock:
            self._check_stray(self.line.drain(), text)
            self.line.write(text.encode("ascii") + b"\r", text)
            if kind == "none":
                self.line.last_unconfirmed = text
        return Pending(text, kind, self.line.clock() + (self.timeout_s if timeout_s is None else timeout_s))

    def finish(self, pending: Pending) -> str:
        """The answer to ``pending`` ('' when the answer mode sends none); raises the matching
        :class:`DriveError` on an error string, garbage or timeout."""
        if pending.kind == "none":
            return ""
        with self.line.lock:
            while True:
                try:
                    line = self.line.read_line(pending.deadline, pending.text)
                except DriveTimeout as exc:
                    raise self._err(DriveTimeout, f"no answer to {pending.text!r} within {self.timeout_s * 1e3:.0f} ms"
                                    + (f" (partial {exc.answer!r})" if exc.answer else ""), pending.text, exc.answer) from None
                except PortLost as exc:
                    raise self._err(PortLost, str(exc), pending.text) from None
                cls = classify_error(line)
                if cls is not None:
                    raise self._err(cls, f"{pending.text!r} answered {line!r}"
                                    + (f" (or the answer belongs to the unconfirmed {self.line.last_unconfirmed!r} before it)"
                                       if self.line.last_unconfirmed else ""), pending.text, line)
                if line in ASYNC_ANSWERS:  # a notification, not our answer
                    self.line.async_lines += 1
                    continue
                self.line.last_unconfirmed = None  # answered in order: everything before it went through
                if pending.kind == "raw":
                    return line
                if pending.kind == "ok":
                    if line == OK:
                        return line
                    raise self._err(BadAnswer, f"{pending.text!r} answered {line!r}, expected 'OK'", pending.text, line)
                if pending.kind == "save":
                    if line.lower().startswith("eeprom writing done"):
                        return line
                    raise self._err(BadAnswer, f"{pending.text!r} answered {line!r}, expected {EEPROM_DONE!r}", pending.text, line)
                if line == OK:  # a late confirmation where a value is due: out of step
                    raise self._err(BadAnswer, f"{pending.text!r} answered 'OK' where a value is due (answers out of step)", pending.text, line)
                return line

    def command(self, cmd: str, arg: int | None = None, timeout_s: float | None = None) -> str:
        """Send one command and return its answer: the value line of a query, "OK" for a
        set/motion command in ANSW2, '' in ANSW0/1. Raises :class:`DriveError` subclasses."""
        with self.line.lock:
            return self.finish(self.start(cmd, arg, timeout_s))

    def query_int(self, cmd: str) -> int:
        text = self.command(cmd)
        if not _INT_RE.fullmatch(text):
            raise self._err(BadAnswer, f"{format_command(self.node, cmd)!r} answered {text!r}, expected an integer",
                            format_command(self.node, cmd), text)
        return int(text)

    def connect(self, answer_mode: AnswerMode | int | None = None) -> int:
        """Put the drive into ``answer_mode`` and check it answers; returns its node address.

        The drive's current mode is unknown (stored in its EEPROM), so whether ``ANSW`` itself
        is confirmed is unknown too: ``ANSW<m>`` and ``GNODEADR`` are sent together and one "OK"
        before the node number is accepted (the confirmation of ``ANSW``, if any)."""
        mode = self.answer_mode if answer_mode is None else AnswerMode(answer_mode)
        answ = format_command(self.node, "ANSW", int(mode))
        query = format_command(self.node, "GNODEADR")
        with self.line.lock:
            self.line.drain()
            self.line.write(f"{answ}\r{query}\r".encode("ascii"), f"{answ} {query}")
            self.answer_mode = mode
            pending = Pending(query, "value", self.line.clock() + self.timeout_s)
            seen_ok = False
            while True:
                line = self.finish(Pending(query, "raw", pending.deadline))
                if line == OK and not seen_ok:
                    seen_ok = True
                    continue
                if not _INT_RE.fullmatch(line):
                    raise self._err(BadAnswer, f"{answ!r} + {query!r} answered {line!r}, expected the node number", query, line)
                return int(line)

    # -- typed helpers: motion
    def enable(self) -> str:
        """``EN``: power stage on."""
        return self.command("EN")

    def disable(self) -> str:
        """``DI``: power stage off (the motor is no longer held)."""
        return self.command("DI")

    def load_absolute(self, counts: int) -> str:
        """``LA``: load an absolute target position [counts]; :meth:`move` starts it."""
        return self.command("LA", int(counts))

    def load_relative(self, counts: int) -> str:
        """``LR``: load a target relative to the last target [counts]."""
        return self.command("LR", int(counts))

    def move(self) -> str:
        """``M``: activate position control and start the move to the loaded target (profile
        from SP, AC, DEC)."""
        return self.command("M")

    def velocity(self, rpm: int) -> str:
        """``V``: velocity mode at ``rpm`` (motor); ``V0`` brings the axis to rest with DEC."""
        return self.command("V", int(rpm))

    def home(self, counts: int | None = None) -> str:
        """``HO[n]``: set the actual position to ``counts`` (0 if omitted)."""
        return self.command("HO", None if counts is None else int(counts))

    def notify_position(self, counts: int | None = None) -> str:
        """``NP[n]``: answer "p" asynchronously when the position (or the target) is reached."""
        return self.command("NP", None if counts is None else int(counts))

    # -- typed helpers: settings
    def set_max_speed(self, rpm: int) -> str:
        """``SP``: maximum speed [motor rpm]."""
        return self.command("SP", int(rpm))

    def set_accel(self, per_s2: int) -> str:
        """``AC``: acceleration [1/s^2] (motor revolutions per s^2)."""
        return self.command("AC", int(per_s2))

    def set_decel(self, per_s2: int) -> str:
        """``DEC``: deceleration [1/s^2]."""
        return self.command("DEC", int(per_s2))

    def set_limits(self, lower: int, upper: int) -> None:
        """``LL``: position range limits [counts]; a negative argument is the lower, a positive
        one the upper limit, so the range must contain 0. :meth:`activate_limits` turns them on."""
        lower, upper = int(lower), int(upper)
        if not lower < 0 < upper:
            raise ValueError(f"LL needs lower < 0 < upper (the sign selects the limit), got {lower}, {upper}")
        self.command("LL", lower)
        self.command("LL", upper)

    def activate_limits(self, on: bool = True) -> str:
        """``APL1`` / ``APL0``: respect / ignore the LL limits."""
        return self.command("APL", 1 if on else 0)

    def set_peak_current(self, ma: int) -> str:
        """``LPC``: peak current limit [mA]."""
        return self.command("LPC", int(ma))

    def set_cont_current(self, ma: int) -> str:
        """``LCC``: continuous current limit [mA]."""
        return self.command("LCC", int(ma))

    def set_node_address(self, node: int) -> str:
        """``NODEADR``: give the drive a node number (1..255; factory 0). Save with EEPSAV."""
        return self.command("NODEADR", int(node))

    def set_baud(self, baud: int) -> str:
        """``BAUD``: the drive switches rate after answering; reopen the port at the new rate."""
        if int(baud) not in BAUD_RATES:
            raise ValueError(f"baud must be one of {BAUD_RATES}, got {baud!r}")
        return self.command("BAUD", int(baud))

    def set_encoder_resolution(self, counts_per_rev: int) -> str:
        """``ENCRES``: encoder resolution [counts per motor revolution, 4 x lines]."""
        return self.command("ENCRES", int(counts_per_rev))

    def save(self) -> str:
        """``EEPSAV``: store the settings (answers "EEPROM writing done")."""
        return self.command("EEPSAV", timeout_s=max(self.timeout_s, 1.0))

    # -- typed helpers: queries
    def position(self) -> int:
        """``POS``: actual position [counts]."""
        return self.query_int("POS")

    def target_position(self) -> int:
        """``TPOS``: target position [counts]."""
        return self.query_int("TPOS")

    def velocity_actual(self) -> int:
        """``GN``: actual speed [motor rpm]."""
        return self.query_int("GN")

    def current(self) -> int:
        """``GRC``: actual current [mA]."""
        return self.query_int("GRC")

    def temperature(self) -> int:
        """``TEM``: housing temperature [deg C]."""
        return self.query_int("TEM")

    def status(self) -> OperationStatus:
        """``OST``: operation status register, decoded."""
        return OperationStatus.decode(self.query_int("OST"))

    def get_status(self) -> dict:
        """``GST``: the 7-flag status string of the predecessor models, decoded."""
        return decode_gst(self.command("GST"))

    def node_address(self) -> int:
        """``GNODEADR``: the drive's node number."""
        return self.query_int("GNODEADR")

    def encoder_resolution(self) -> int:
        """``GENCRES``: encoder resolution [counts/rev]. (Query name assumed from the
        ``G``+setter naming of the other queries; older firmware may answer "Unknown command".)"""
        return self.query_int("GENCRES")

    def limits(self) -> tuple[int, int]:
        """``GNL``, ``GPL``: the loaded lower and upper position limits [counts]."""
        return self.query_int("GNL"), self.query_int("GPL")

    def version(self) -> str:
        return self.command("VER")


__all__ = [
    "AnswerMode", "BAUD_RATES", "BITS_PER_BYTE", "BadAnswer", "CommandNotAvailable", "DriveError", "DriveTimeout",
    "FlashDefect", "InvalidParameter", "McdcDrive", "McdcLine", "OperationStatus", "Overtemperature", "Pending",
    "PortLost", "UnknownCommand", "classify_error", "decode_gst", "format_command", "open_port",
]
