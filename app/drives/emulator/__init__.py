"""MCDC 3006 S drives on pseudo-terminals, for running and testing without hardware
(``riskspace drives-emulator``, ``python -m app.drives.emulator``).

- :mod:`.model`       — :class:`EmulatedDrive`: settings, motion profile, current model, status, faults
- :mod:`.interpreter` — the command language: a parsed line run on the drives it addresses, answered
- :mod:`.pty_port`    — :class:`EmulatedPort`: a pseudo-terminal, line speed, collisions, noise
- :mod:`.scheduler`   — the I/O thread, the timed actions and the ~1 kHz physics
- :mod:`.rig`         — :class:`DriveEmulator`: the ports wired to the arm's joints, the log, the drives file
- :mod:`.cli`         — :func:`emulator_main`

Frames are parsed and formatted, status words encoded, with the host's own
:mod:`app.drives.protocol` code.
"""

from app.drives.emulator.cli import emulator_main
from app.drives.emulator.interpreter import LogEntry
from app.drives.emulator.model import EmulatedDrive
from app.drives.emulator.pty_port import EmulatedPort
from app.drives.emulator.rig import DriveEmulator, PortSpec

__all__ = ["DriveEmulator", "EmulatedDrive", "EmulatedPort", "LogEntry", "PortSpec", "emulator_main"]
