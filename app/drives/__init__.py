"""FAULHABER MCDC 3006 S drives: ASCII protocol (pyserial), drives file, RS-232 bandwidth check,
pseudo-terminal emulator and the guarded 200 Hz position streamer (see docs/drives.md).

Modules (one concept each):

- :mod:`app.drives.protocol`   — the ``[node]CMD[arg]<CR>`` protocol: framing, errors, line, drive, status
- :mod:`app.drives.config`     — :class:`DrivesConfig`, the drives TOML file and rad <-> counts / rpm
- :mod:`app.drives.bandwidth`  — bytes per 5 ms cycle per port against its baud rate
- :mod:`app.drives.hardware`   — :class:`McdcHardware`: on_activate (arming), read, write, on_deactivate
- :mod:`app.drives.interlocks` — :class:`StopCause` and the interlocks, small functions returning one
- :mod:`app.drives.safe_stop`  — the stop of every axis at once (V0, rest, DI)
- :mod:`app.drives.streamer`   — :class:`DriveStreamer`, the read -> limit -> write loop and its schedule
- :mod:`app.drives.emulator`   — :class:`DriveEmulator`, MCDC drives on pseudo-terminals
- :mod:`app.drives.stop_bench` — fault -> last-axis V0 per fault kind against the emulator (``python -m app.drives.stop_bench``)
"""
