"""What can go wrong talking to a drive: :class:`DriveError` and its kinds, and which of the
manual's error answers is which."""

from __future__ import annotations

from app.drives.protocol.framing import (COMMAND_NOT_AVAILABLE, FLASH_DEFECT, INVALID_PARAMETER, OVERTEMPERATURE,
                                         UNKNOWN_COMMAND)
from app.errors import RiskspaceError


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
ERROR_ANSWERS: tuple[tuple[str, type[DriveError]], ...] = tuple((text.lower(), cls) for text, cls in (
    (UNKNOWN_COMMAND, UnknownCommand),
    (INVALID_PARAMETER, InvalidParameter),
    (COMMAND_NOT_AVAILABLE, CommandNotAvailable),
    (OVERTEMPERATURE, Overtemperature),
    (FLASH_DEFECT, FlashDefect),
))


def classify_error(text: str) -> type[DriveError] | None:
    """The :class:`DriveError` subclass for one of the manual's error strings, else None."""
    t = text.strip().lower()
    for prefix, cls in ERROR_ANSWERS:
        if t.startswith(prefix):
            return cls
    return None
