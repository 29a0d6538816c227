"""One MCDC drive (a node) on an RS-232 line: transactions (send, read the answer, check it)
and the typed commands. Units are the drive's own: positions in encoder counts (increments,
ENCRES per motor revolution), speeds in motor rpm, accelerations in 1/s^2, currents in mA."""

from __future__ import annotations

from app.drives.protocol.errors import BadAnswer, DriveTimeout, PortLost, classify_error
from app.drives.protocol.framing import (ASYNC_ANSWERS, BAUD_RATES, EEPROM_DONE, INT_RE, OK, AnswerMode, answer_kind,
                                         command_bytes, format_command)
from app.drives.protocol.line import McdcLine, Pending
from app.drives.protocol.status import OperationStatus, decode_gst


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
        kind = answer_kind(cmd, self.answer_mode)
        with self.line.lock:
            self._check_stray(self.line.drain(), text)
            self.line.write(command_bytes(text), text)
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
        if not INT_RE.fullmatch(text):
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
            self.line.write(command_bytes(answ, query), f"{answ} {query}")
            self.answer_mode = mode
            pending = Pending(query, "value", self.line.clock() + self.timeout_s)
            seen_ok = False
            while True:
                line = self.finish(Pending(query, "raw", pending.deadline))
                if line == OK and not seen_ok:
                    seen_ok = True
                    continue
                if not INT_RE.fullmatch(line):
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
