"""The FAULHABER Motion Control ASCII protocol (MCDC 3006 S, MCBL/MCDC 300x RS) over RS-232.

- :mod:`.framing` — the frame ``[node]CMD[arg]<CR>`` / ``answer<CR><LF>``, answer texts, noise
- :mod:`.errors`  — :class:`DriveError` and its kinds; which error answer is which
- :mod:`.line`    — :class:`McdcLine`, one serial port shared by the drives on it; :func:`open_port`
- :mod:`.drive`   — :class:`McdcDrive`, one drive (node): transactions and typed commands
- :mod:`.status`  — :class:`OperationStatus` (``OST``) and ``GST``, decoded and encoded
"""

from app.drives.protocol.drive import McdcDrive
from app.drives.protocol.errors import (ERROR_ANSWERS, BadAnswer, CommandNotAvailable, DriveError, DriveTimeout, FlashDefect,
                                        InvalidParameter, Overtemperature, PortLost, UnknownCommand, classify_error)
from app.drives.protocol.framing import (ASYNC_ANSWERS, BAUD_RATES, BITS_PER_BYTE, DEFAULT_BAUD, EEPROM_DONE, OK,
                                         QUERY_COMMANDS, SAVE_COMMANDS, XOFF, XON, AnswerMode, format_command)
from app.drives.protocol.line import McdcLine, Pending, open_port
from app.drives.protocol.status import OperationStatus, decode_gst

__all__ = [
    "ASYNC_ANSWERS", "AnswerMode", "BAUD_RATES", "BITS_PER_BYTE", "BadAnswer", "CommandNotAvailable", "DEFAULT_BAUD",
    "DriveError", "DriveTimeout", "EEPROM_DONE", "ERROR_ANSWERS", "FlashDefect", "InvalidParameter", "McdcDrive",
    "McdcLine", "OK", "OperationStatus", "Overtemperature", "Pending", "PortLost", "QUERY_COMMANDS", "SAVE_COMMANDS",
    "UnknownCommand", "XOFF", "XON", "classify_error", "decode_gst", "format_command", "open_port",
]
