"""The emulated drives' command language: one received line, parsed with the host's framing, run
on every drive it addresses, answered as an MCDC answers.

* a node selects one drive, no node reaches every drive on the line (the port makes several
  answers at once collide into noise, as on a real net); unknown commands answer
  ``Unknown command!``, bad or missing arguments ``Invalid parameter!``, known but unsupported
  ones ``Command not available!``;
* answer modes: ANSW0/1 answer queries only (ANSW1 also the asynchronous "p" of NP), ANSW2
  answers "OK" to every executed command; errors are answered in every mode;
* a drive that is ``mute`` executes and never answers (``mute_from``: from that command on).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from app.drives.protocol.framing import (BAUD_RATES, COMMAND_NOT_AVAILABLE, EEPROM_DONE, INVALID_PARAMETER, OK,
                                         OVERTEMPERATURE, UNKNOWN_COMMAND, Frame)

ERR_UNKNOWN = UNKNOWN_COMMAND + "!"
ERR_INVALID = INVALID_PARAMETER + "!"
ERR_NOT_AVAILABLE = COMMAND_NOT_AVAILABLE + "!"
ERR_OVERTEMP = OVERTEMPERATURE + "!"
INT32 = 2**31 - 1
# commands a real MCDC knows that the emulator does not model
NOT_MODELLED = frozenset({"PROGSEQ", "ENPROG", "DIPROG", "CONTMOD", "STEPMOD", "APCMOD", "ENCMOD", "HALLSPEED", "SOR",
                          "GEARMOD", "VOLTMOD", "IXRMOD", "CORRIDOR", "POR", "I", "PP", "PD", "CI"})


@dataclass
class LogEntry:
    """One command line the emulator received (``t`` is time.monotonic at execution)."""

    t: float
    port: int
    text: str  # as received, without <CR>
    node: int | None  # the node number in the command (None: broadcast)
    cmd: str | None
    arg: int | None
    answers: tuple[str, ...]  # what was sent back (one per answering drive)
    drives: tuple[int, ...]  # addresses of the drives that executed it



def interpret(drives, frame: Frame, port: int) -> tuple[list, LogEntry]:
    """Run ``frame`` on every drive of ``drives`` it addresses. Returns the answers to send,
    ``[(drive, text)]`` in wiring order, and the log entry."""
    responders = [d for d in drives if frame.node is None or d.address == frame.node]
    answers = []
    for d in responders:
        if frame.cmd is None:
            ans = ERR_UNKNOWN
        elif not frame.arg_ok:
            ans = ERR_INVALID
        else:
            ans = execute(d, frame.cmd, frame.arg)
        if d.mute_from is not None and frame.cmd == d.mute_from.upper():
            d.mute = True
        if ans is not None and not d.mute:
            answers.append((d, ans))
    cmd, arg = (frame.cmd, frame.arg) if responders else (None, None)
    entry = LogEntry(time.monotonic(), port, frame.text, frame.node, cmd, arg, tuple(a for _, a in answers),
                     tuple(d.address for d in responders))
    return answers, entry


def execute(d, cmd: str, arg: int | None) -> str | None:
    """Run one parsed command on drive ``d``; the answer line (without CR LF) or None for no answer."""
    ok = OK if d.answer_mode == 2 else None
    spec = _COMMANDS.get(cmd)
    if spec is None:
        return ERR_NOT_AVAILABLE if cmd in NOT_MODELLED else ERR_UNKNOWN
    rule, lo, hi = spec
    if rule == "none" and arg is not None:
        return ERR_INVALID
    if rule == "req" and arg is None:
        return ERR_INVALID
    if arg is not None and lo is not None and not lo <= arg <= hi:
        return ERR_INVALID
    if d.overtemperature and cmd in ("EN", "M", "V", "LA", "LR", "HO"):
        return ERR_OVERTEMP
    q = _QUERIES.get(cmd)
    if q is not None:
        return q(d)
    if cmd in _SETTINGS:
        setattr(d, _SETTINGS[cmd], arg)
    elif cmd == "EN":
        d.enabled = True
        d.vel = 0.0
    elif cmd == "DI":
        d.enabled = False
        d.vel = 0.0
    elif cmd == "LR":
        d.target = int(d.target + arg)
    elif cmd == "M":
        d.command_t, d.arrived_t = time.monotonic(), None
        tgt = d.target
        if d.limits_active:
            tgt = max(d.lower_limit, min(d.upper_limit, tgt))
        if d.mode != "position":
            d.mode = "position"
        d.active_target = tgt
    elif cmd == "V":
        d.command_t = time.monotonic()
        d.mode = "velocity"
        d.v_target = arg / 60.0 * d.encres
    elif cmd == "HO":
        d.pos = float(arg or 0)
        d.target = d.active_target = int(d.pos)
    elif cmd == "NP":
        d.notify_pending = True
    elif cmd == "LL":
        if arg == 0:
            return ERR_INVALID
        if arg > 0:
            d.upper_limit = arg
        else:
            d.lower_limit = arg
    elif cmd == "APL":
        if arg not in (0, 1):
            return ERR_INVALID
        d.limits_active = bool(arg)
    elif cmd == "ANSW":
        d.answer_mode = arg
        ok = OK if arg == 2 else None
    elif cmd == "BAUD":
        if arg not in BAUD_RATES:
            return ERR_INVALID
        d.baud = arg
    elif cmd in ("EEPSAV", "SAVE"):
        return EEPROM_DONE
    return ok


# command -> (argument rule, min, max); rule: none | req | opt
_COMMANDS: dict[str, tuple[str, int | None, int | None]] = {
    "EN": ("none", None, None), "DI": ("none", None, None), "M": ("none", None, None),
    "LA": ("req", -INT32, INT32), "LR": ("req", -INT32, INT32), "V": ("req", -30000, 30000),
    "HO": ("opt", -INT32, INT32), "NP": ("opt", -INT32, INT32),
    "SP": ("req", 0, 30000), "AC": ("req", 1, 30000), "DEC": ("req", 1, 30000), "LL": ("req", -INT32, INT32),
    "APL": ("req", 0, 1), "LPC": ("req", 0, 12000), "LCC": ("req", 0, 12000), "ANSW": ("req", 0, 2),
    "NODEADR": ("req", 0, 255), "BAUD": ("req", 600, 115200), "ENCRES": ("req", 1, 65535),
    "EEPSAV": ("none", None, None), "SAVE": ("none", None, None),
}
# commands that only store their argument: command -> the drive's attribute
_SETTINGS = {"LA": "target", "SP": "sp_rpm", "AC": "ac", "DEC": "dec", "LPC": "peak_current_ma", "LCC": "cont_current_ma",
             "NODEADR": "address", "ENCRES": "encres"}
_QUERIES = {
    "POS": lambda d: str(d.position_counts), "TPOS": lambda d: str(d.target), "GN": lambda d: str(int(round(d.velocity_rpm))),
    "GV": lambda d: str(int(round(d.v_target * 60.0 / d.encres))), "GRC": lambda d: str(int(round(d.current_ma))),
    "GCL": lambda d: str(d.cont_current_ma if d._i2t > d.cont_current_ma**2 else d.peak_current_ma),
    "GSP": lambda d: str(d.sp_rpm), "GAC": lambda d: str(d.ac), "GDEC": lambda d: str(d.dec),
    "GPL": lambda d: str(d.upper_limit), "GNL": lambda d: str(d.lower_limit), "GCC": lambda d: str(d.cont_current_ma),
    "GPC": lambda d: str(d.peak_current_ma), "OST": lambda d: str(d.ost()), "GST": lambda d: d.gst(),
    "GFS": lambda d: f"{int(d.overtemperature)}{int(d.current_limiting)}0{int(d.overvoltage)}",
    "GNODEADR": lambda d: str(d.address), "GENCRES": lambda d: str(d.encres), "VER": lambda d: "Version 3.0 (riskspace emulator)",
    "GTYP": lambda d: "MCDC 3006 S", "GSER": lambda d: str(3006000 + d.address), "TEM": lambda d: "95" if d.overtemperature else "35",
}
for _q in _QUERIES:
    _COMMANDS.setdefault(_q, ("none", None, None))
