"""The MCDC frame: what one command and one answer look like as text and bytes on the wire.

FAULHABER "Communication and Function Manual", §2.3.2 and §5::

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
  Bytes that are not printable ASCII, CR, LF, XON or XOFF are line noise.

The host (:mod:`.line`, :mod:`.drive`) and the emulator (:mod:`app.drives.emulator`) both
format and parse frames with the functions here.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import IntEnum

BITS_PER_BYTE = 10  # 8N1: start bit + 8 data bits + stop bit
BAUD_RATES = (600, 1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)  # manual §3.6
DEFAULT_BAUD = 9600  # factory setting
XON, XOFF = 0x11, 0x13
CR, LF = 0x0D, 0x0A


class AnswerMode(IntEnum):
    """``ANSW`` answer mode. Confirmed: with ANSW2 every successfully executed command answers
    "OK". Assumed (manual text not found verbatim): ANSW0 suppresses asynchronous responses,
    ANSW1 allows them; neither confirms set/motion commands; queries always answer."""

    ANSW0 = 0
    ANSW1 = 1
    ANSW2 = 2


# answers (without <CR><LF>)
OK = "OK"
EEPROM_DONE = "EEPROM writing done"
# asynchronous notifications: NP -> "p" (position reached), NV -> "v" (assumed), NE -> "r" (error)
ASYNC_ANSWERS = frozenset({"p", "v", "r"})
# the manual's error answers (older firmware adds a "!")
UNKNOWN_COMMAND = "Unknown command"
INVALID_PARAMETER = "Invalid parameter"
COMMAND_NOT_AVAILABLE = "Command not available"
OVERTEMPERATURE = "Overtemperature"  # "Overtemperature - drive disabled"
FLASH_DEFECT = "Flash defect"

# commands that always answer a value line (manual §5.2 / §5.5 query commands)
QUERY_COMMANDS = frozenset({
    "POS", "TPOS", "GV", "GN", "GU", "GRU", "GCL", "GRC", "TEM", "OST", "GST", "GFS", "GAST", "SWS",
    "GTYP", "GSER", "VER", "GNODEADR", "GENCRES", "GSP", "GAC", "GDEC", "GPL", "GNL", "GCC", "GPC",
    "GADV", "GMOD", "GANSW", "GBAUD",
})
SAVE_COMMANDS = frozenset({"EEPSAV", "SAVE"})
INT_RE = re.compile(r"[-+]?\d+")
_CMD_RE = re.compile(r"[A-Za-z]+")
_FRAME_RE = re.compile(r"(\d*)([A-Z]+)(.*)")


def format_command(node: int | None, cmd: str, arg: int | None = None) -> str:
    """``[node]CMD[arg]`` without the <CR> (the text logged and put in error messages)."""
    if not _CMD_RE.fullmatch(cmd):
        raise ValueError(f"command must be letters only, got {cmd!r}")
    if node is not None and not 0 <= int(node) <= 255:
        raise ValueError(f"node must be 0..255, got {node!r}")
    head = "" if node is None else str(int(node))
    tail = "" if arg is None else str(int(arg))
    return f"{head}{cmd.upper()}{tail}"


def command_bytes(*texts: str) -> bytes:
    """Formatted commands as they go on the wire, each ended by <CR>, in one write."""
    return b"".join(t.encode("ascii") + b"\r" for t in texts)


def answer_bytes(text: str) -> bytes:
    """One answer line as a drive sends it: ``text<CR><LF>``."""
    return text.encode() + b"\r\n"


@dataclass(frozen=True)
class Frame:
    """One received command line, parsed (the inverse of :func:`format_command`). ``cmd`` None:
    no command in it; ``arg_ok`` False: the text after the command is not an integer."""

    text: str  # as received, without <CR>
    node: int | None
    cmd: str | None
    arg: int | None
    arg_ok: bool = True


def parse_command(raw: bytes) -> Frame | None:
    """A command line as a drive reads it: case-insensitive, spaces, tabs and LF ignored. None
    for an empty line."""
    text = raw.decode("ascii", "replace").replace("\n", "").replace(" ", "").replace("\t", "")
    if not text:
        return None
    m = _FRAME_RE.fullmatch(text.upper())
    if m is None:
        return Frame(raw.decode("ascii", "replace"), None, None, None)
    node = int(m.group(1)) if m.group(1) else None
    rest = m.group(3)
    if rest == "":
        return Frame(raw.decode("ascii", "replace"), node, m.group(2), None)
    if INT_RE.fullmatch(rest):
        return Frame(raw.decode("ascii", "replace"), node, m.group(2), int(rest))
    return Frame(raw.decode("ascii", "replace"), node, m.group(2), None, arg_ok=False)


def answer_kind(cmd: str, mode: AnswerMode | int) -> str:
    """What a command answers: ``"value"`` (a query), ``"save"`` (EEPROM writing done), ``"ok"``
    (a set/motion command in ANSW2) or ``"none"`` (one in ANSW0/1)."""
    c = cmd.upper()
    if c in QUERY_COMMANDS:
        return "value"
    if c in SAVE_COMMANDS:
        return "save"
    return "ok" if mode == AnswerMode.ANSW2 else "none"


def is_printable(b: int) -> bool:
    return 0x20 <= b <= 0x7E


def is_noise(b: int) -> bool:
    """A byte that no frame carries (not printable, not a terminator, not flow control)."""
    return not is_printable(b) and b not in (CR, LF, XON, XOFF)


NOISE_BYTES = bytes(b for b in range(256) if is_noise(b))


def clean_line(raw: bytes) -> tuple[str, int]:
    """One received line (its LF taken off): the printable text, stripped, and how many bytes
    of it were noise (CR, XON and XOFF are not)."""
    clean = bytes(b for b in raw if is_printable(b))
    return clean.decode("ascii").strip(), sum(1 for b in raw if is_noise(b))
