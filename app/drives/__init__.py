"""FAULHABER MCDC 3006 S drives: ASCII protocol (pyserial), drives file, RS-232 bandwidth check,
pseudo-terminal emulator and the guarded 200 Hz position streamer (see docs/drives.md).

Modules (one concept each):

- :mod:`app.drives.protocol`  — :class:`McdcDrive`, the ``[node]CMD[arg]<CR>`` protocol on one RS-232 line
- :mod:`app.drives.config`    — :class:`DrivesConfig`, the drives TOML file and rad <-> counts / rpm
- :mod:`app.drives.bandwidth` — bytes per 5 ms cycle per port against its baud rate
- :mod:`app.drives.emulator`  — :class:`DriveEmulator`, MCDC drives on pseudo-terminals
- :mod:`app.drives.streamer`  — :class:`DriveStreamer`, arming, streaming and the interlocks
- :mod:`app.drives.stop_bench` — fault -> last-axis V0 per fault kind against the emulator (``python -m app.drives.stop_bench``)
"""
