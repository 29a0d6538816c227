"""TCP ports of the servers (API, UI): a port the user names is that port or an error naming it.

viser moves a busy port silently to the next free one, so a person opening :8080 could meet
another server; :func:`check_free` is asked first, and :func:`claimed` checks what was bound.
Port 0 asks the OS for a free port (the caller prints the one it got).
"""

from __future__ import annotations

import errno
import socket

from app.errors import RiskspaceError


class PortInUse(RiskspaceError):
    """The port asked for is taken (or cannot be bound on that host)."""


def _family(host: str, port: int):
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise PortInUse(f"cannot bind {host!r}: {exc.strerror or exc}") from exc
    fam, _, _, _, addr = infos[0]
    return fam, addr


def in_use_message(what: str, host: str, port: int, flag: str, why: str = "in use") -> str:
    return f"the {what} port {port} on {host} is {why} ({flag} N picks another, {flag} 0 a free one)"


def check_free(host: str, port: int, what: str, flag: str) -> None:
    """Raise :class:`PortInUse` naming ``port`` (and ``flag``, the option that sets it) when a
    server could not listen on ``host:port`` now. Binds with ``SO_REUSEADDR`` as asyncio's and
    uvicorn's servers do, so a port in TIME_WAIT counts as free and a listening one does not."""
    if port == 0:
        return
    if not 0 < port < 65536:
        raise PortInUse(f"{flag} {port}: a port is 1..65535 (or 0 for a free one)")
    fam, addr = _family(host, port)
    sock = socket.socket(fam, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
    except OSError as exc:
        why = "in use" if exc.errno == errno.EADDRINUSE else f"not available: {exc.strerror or exc}"
        raise PortInUse(in_use_message(what, host, port, flag, why)) from exc
    finally:
        sock.close()


def claimed(asked: int, got: int, what: str, host: str, flag: str) -> None:
    """After a server started: it must be on the port asked for (any port when 0 was asked)."""
    if asked != 0 and got != asked:
        raise PortInUse(in_use_message(what, host, asked, flag))
