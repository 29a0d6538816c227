"""Skeleton inputs composed at the top: the CLI's ``--source`` spec turned into a source.

``file:PATH.ndjson`` -> :class:`~app.skeleton.file.FileSource`, ``udp:HOST:PORT[?allow=IP,...]``
-> :class:`~app.skeleton.udp.UdpSource`, ``osc:HOST:PORT[?allow=IP,...]`` ->
:class:`~app.skeleton.osc.OscSource`, ``sim:NAME`` -> None (the engine drives the simulated
scenario itself; NAME is checked against :data:`app.sim.scenarios.SCENARIOS`).

This module stands above both :mod:`app.skeleton` (the sources) and :mod:`app.sim` (the
scenarios), so that neither has to know the other.
"""

from __future__ import annotations

import urllib.parse

from app.errors import ParamError
from app.sim.scenarios import SCENARIOS
from app.skeleton.file import FileSource
from app.skeleton.format import RejectCounter
from app.skeleton.intake import AllowList
from app.skeleton.osc import OscSource
from app.skeleton.udp import UdpSource

SPEC_FORMS = ("file:PATH.ndjson", "udp:HOST:PORT[?allow=IP,...]", "osc:HOST:PORT[?allow=IP,...]", "sim:NAME")

_KW = {  # the keyword options each kind of source takes
    "file": ("realtime", "loop", "speed", "clock", "sleep"),
    "udp": ("poll_s", "allow", "max_rate_hz", "max_datagram_hz", "max_total_hz", "clock"),
    "osc": ("sensor", "timeout_s", "units", "poll_s", "group_s", "allow", "max_rate_hz", "max_datagram_hz", "max_total_hz",
            "clock"),
    "sim": (),
}
_QUERY = {"udp": ("allow",), "osc": ("allow",)}  # options that may be given in the spec: udp:H:P?allow=IP,IP


def make_source(spec: str, sink, rejects: RejectCounter | None = None, **kw):
    """A source (not started) for a CLI spec: ``file:PATH.ndjson`` -> :class:`FileSource`,
    ``udp:HOST:PORT`` -> :class:`UdpSource`, ``osc:HOST:PORT`` -> :class:`OscSource`,
    ``sim:NAME`` -> None (the engine drives simulated scenarios; NAME is checked). ``kw`` go to
    the source (file: realtime, loop, speed, clock, sleep; udp: poll_s, allow, max_rate_hz,
    max_datagram_hz, max_total_hz, clock; osc: sensor, timeout_s, units, poll_s, group_s, allow,
    max_rate_hz, max_datagram_hz, max_total_hz, clock). udp and osc take ``?allow=IP,IP/NN,...``
    in the spec: datagrams from any other sender are dropped (``not_allowed``). Raises
    ParamError naming the valid forms."""
    if not isinstance(spec, str) or ":" not in spec:
        raise _spec_error(spec, "missing KIND:")
    kind, _, rest = spec.partition(":")
    if kind not in _KW:
        raise _spec_error(spec, f"unknown source kind {kind[:20]!r}")
    bad = sorted(set(kw) - set(_KW[kind]))
    if bad:
        raise ParamError("source", f"{kind} sources take no option {', '.join(bad)}; valid: {', '.join(_KW[kind]) or 'none'}")
    if kind == "sim":
        if rest not in SCENARIOS:
            raise _spec_error(spec, f"sim: unknown scenario {rest[:40]!r} (scenarios: {', '.join(SCENARIOS)})")
        return None
    if kind == "file":
        if not rest:
            raise _spec_error(spec, "file: empty path")
        return FileSource(rest, sink, rejects, **kw)
    rest, query = _spec_query(kind, rest, spec)
    for k in query:
        if k in kw:
            raise ParamError("source", f"{k} given both in the spec and as an option")
    kw = {**kw, **query}
    host, port = _host_port(kind, rest, spec)
    if kind == "udp":
        return UdpSource(host, port, sink, rejects, **kw)
    return OscSource(host, port, sink, rejects, **kw)


def _host_port(kind: str, rest: str, spec: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6addr]:PORT`` for IPv6) -> (host, port)."""
    if rest.startswith("["):
        end = rest.find("]")
        if end < 0 or rest[end + 1:end + 2] != ":":
            raise _spec_error(spec, f"{kind}: expected [IPV6]:PORT")
        host, port_s = rest[1:end], rest[end + 2:]
    else:
        host, sep, port_s = rest.rpartition(":")
        if not sep or ":" in host:
            raise _spec_error(spec, f"{kind}: expected HOST:PORT (IPv6 as [ADDR]:PORT)")
    if not host:
        raise _spec_error(spec, f"{kind}: empty host")
    if not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise _spec_error(spec, f"{kind}: port {port_s!r} is not an integer in [0, 65535]")
    return host, int(port_s)


def _spec_query(kind: str, rest: str, spec: str) -> tuple[str, dict]:
    """Split ``HOST:PORT?allow=IP,IP`` into the address part and its options."""
    addr, sep, query = rest.partition("?")
    if not sep:
        return rest, {}
    if kind not in _QUERY:
        raise _spec_error(spec, f"{kind}: takes no ?options")
    out: dict = {}
    for part in query.split("&"):
        name, eq, value = part.partition("=")
        name = name.strip()
        if name not in _QUERY[kind] or not eq:
            raise _spec_error(spec, f"{kind}: unknown option {name[:20]!r} (valid: {', '.join(_QUERY[kind])}=VALUE)")
        if name in out:
            raise _spec_error(spec, f"{kind}: option {name!r} given twice")
        items = [urllib.parse.unquote(v).strip() for v in value.split(",")]
        if not any(items):
            raise _spec_error(spec, f"{kind}: {name}= needs at least one IP address")
        out[name] = AllowList([i for i in items if i])
    return addr, out


def _spec_error(spec, why: str) -> ParamError:
    return ParamError("source", f"{why} in {str(spec)[:200]!r}; valid forms: {', '.join(SPEC_FORMS)}")


__all__ = ["make_source", "SPEC_FORMS"]
