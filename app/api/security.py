"""Who may talk to the web servers: the Origin and Host rules shared by the HTTP API and the UI.

A page on another site, opened in the operator's browser, can make that browser send requests
(and open websockets) to ``127.0.0.1``; the browser then sends that page's ``Origin``. A page on a
name the attacker controls can also re-point that name at ``127.0.0.1`` (DNS rebinding): the
browser then sends the attacker's name as ``Host``. So every request and websocket upgrade is
checked before anything else runs:

* ``Host`` must name this server: ``localhost``, ``127.0.0.1``, ``[::1]``, the bound address or
  the address of the interface the connection came in on, with the server's port, or an entry of
  ``--allow-host`` (``name`` = that name with the server's port, ``name:port`` exactly).
  Otherwise 421 (a missing ``Host``: 400).
* ``Origin``, when present, must be this server's own origin (``http://`` + one of the hosts
  above) or an entry of ``--allow-origin``. Otherwise 403. No ``Origin`` (curl, scripts, the
  Python client) is allowed: those are not a browser acting for a page.

:class:`OriginPolicy` decides; :class:`GuardMiddleware` applies it (and the body bounds) in front
of the FastAPI app; :mod:`app.ui.guard` applies it in front of viser's websocket server.
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Iterable

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def host_name(host: str) -> str:
    """An address as it appears in a Host header: lower case, IPv6 in brackets."""
    h = str(host).strip().lower()
    if h.startswith("["):
        return h
    try:
        if ipaddress.ip_address(h).version == 6:
            return f"[{h}]"
    except ValueError:
        pass
    return h


def split_host(value: str) -> tuple[str, int | None] | None:
    """``name[:port]`` / ``[v6][:port]`` -> (name, port or None); None when malformed."""
    v = value.strip().lower()
    if not v or any(c.isspace() or c in "/\\@?#" for c in v):
        return None
    if v.startswith("["):
        end = v.find("]")
        if end < 0:
            return None
        name, rest = v[: end + 1], v[end + 1:]
        if rest and not rest.startswith(":"):
            return None
        port_s = rest[1:] if rest else None
    elif v.count(":") == 1:
        name, port_s = v.split(":")
    elif ":" in v:
        return None  # a bare IPv6 address must be bracketed in Host
    else:
        name, port_s = v, None
    if port_s is None:
        return name, None
    if not port_s.isdigit() or not 0 < int(port_s) < 65536:
        return None
    return name, int(port_s)


class OriginPolicy:
    """The Origin/Host rules of one server (see the module docstring)."""

    def __init__(self, bound_host: str = "127.0.0.1", allow_origins: Iterable[str] = (), allow_hosts: Iterable[str] = ()):
        self.bound_host = host_name(bound_host)
        self.allow_origins = {o.strip().lower().rstrip("/") for o in allow_origins if o and o.strip()}
        self.allow_hosts: set[tuple[str, int | None]] = set()
        for h in allow_hosts:
            parsed = split_host(h) if h else None
            if parsed is None:
                raise ValueError(f"--allow-host {h!r}: expected NAME or NAME:PORT")
            self.allow_hosts.add(parsed)

    def _names(self, local_host: str | None) -> set[str]:
        names = set(LOOPBACK_NAMES) | {self.bound_host}
        if local_host:
            names.add(host_name(local_host))
        return names - {""}  # a wildcard bind ("0.0.0.0", "[::]") stays: an IP literal is never a rebound name

    def host_ok(self, host: str, port: int, local_host: str | None = None) -> bool:
        parsed = split_host(host)
        if parsed is None:
            return False
        name, got_port = parsed
        eff_port = 80 if got_port is None else got_port
        if (name, got_port) in self.allow_hosts or ((name, None) in self.allow_hosts and eff_port == port):
            return True
        return eff_port == port and name in self._names(local_host)

    def origin_ok(self, origin: str, port: int, local_host: str | None = None) -> bool:
        o = origin.strip().lower().rstrip("/")
        if o in self.allow_origins:
            return True
        return o.startswith("http://") and self.host_ok(o[len("http://"):], port, local_host)

    def check(self, host: str | None, origin: str | None, port: int, local_host: str | None = None) -> tuple[int, str] | None:
        """None when allowed, else (HTTP status, why)."""
        if host is None:
            return 400, "a Host header is required"
        if not self.host_ok(host, port, local_host):
            return 421, (f"Host {host!r} is not this server (expected localhost, 127.0.0.1, [::1] or the bound address "
                         f"with port {port}; serve --allow-host NAME adds one)")
        if origin is not None and not self.origin_ok(origin, port, local_host):
            return 403, (f"Origin {origin!r} is not this server's own origin (serve --allow-origin URL adds one)")
        return None


def _json_response(status: int, message: str, field: str | None):
    body = json.dumps({"error": message, "field": field}).encode()
    return status, [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())], body


class BodyTooLarge(Exception):
    pass


class GuardMiddleware:
    """ASGI middleware in front of the API: Origin and Host (:class:`OriginPolicy`), then the body
    bound (``max_body`` bytes, or ``route_max_body[path]``), all before the app sees the request.

    The body is read here (it is small by construction) and handed on whole, so a body that
    grows past the bound while streaming gets a 413 too."""

    def __init__(self, app, policy: OriginPolicy, max_body: int = 64 * 1024, route_max_body: dict[str, int] | None = None):
        self.app = app
        self.policy = policy
        self.max_body = int(max_body)
        self.route_max_body = dict(route_max_body or {})

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {}
        for k, v in scope.get("headers") or ():
            headers.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
        server = scope.get("server") or (None, None)
        local_host, port = server[0], server[1]
        verdict = self.policy.check(headers.get("host"), headers.get("origin"), int(port or 0), local_host)
        if verdict is not None:
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008})
                return
            return await self._respond(send, *_json_response(verdict[0], verdict[1], "origin" if verdict[0] == 403 else "host"))
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        limit = self.route_max_body.get(scope.get("path", ""), self.max_body)
        too_big = _json_response(413, f"request body larger than {limit} bytes", "body")
        declared = headers.get("content-length")
        if declared is not None and declared.strip().isdigit() and int(declared) > limit:
            return await self._respond(send, *too_big)
        chunks, size = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > limit:
                return await self._respond(send, *too_big)
            chunks.append(chunk)
            if not msg.get("more_body"):
                break
        body = b"".join(chunks)
        done = False

        async def replay():
            nonlocal done
            if not done:
                done = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    @staticmethod
    async def _respond(send, status, headers, body):
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
