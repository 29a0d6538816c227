"""The UI's two server-side guards around viser (1.1.1), neither of which viser offers itself.

1. **Origin and Host before the handshake.** viser starts its websocket server with
   ``websockets.asyncio.server.serve(..., process_request=<its static-file handler>)`` and offers
   no hook. Importing this module points the name ``websockets`` *inside viser's infra module
   only* at a thin stand-in whose ``asyncio.server.serve`` wraps viser's ``process_request`` with
   :func:`_guarded_request`: every HTTP request and websocket upgrade to any viser server of this
   process is checked with :class:`~app.api.security.OriginPolicy` first (403 / 421 before a
   single GUI message), then served by viser as before. Extra allowed origins/hosts are
   registered per port (:func:`register_policy`); without an entry the default rules apply, so
   nothing is ever served unchecked. :func:`check_installed` raises if the stand-in is not in
   place and :func:`self_test` asks the running server for a foreign Host (a viser upgrade that
   moved the call fails it): the UI then refuses to start rather than run open.

2. **Messages from a browser that may not change anything are dropped before viser applies
   them.** viser stores a GUI value and broadcasts it to every browser *before* callbacks run (and
   runs no callbacks at all for a browser that has not sent its first camera message), so a check
   in a callback is too late. :func:`install_message_filter` puts ``allow(client_id,
   message)`` in front of viser's server-level dispatch (shared widgets, scene events, share
   requests); a refused GUI update is answered, to that browser only, with the stored value so
   its control goes back. Per-browser widgets (``client.gui``: the unlock box, the arm
   confirmation) are dispatched on that browser's own connection and only reach that browser.
   Requests for a public share tunnel are dropped for everyone.
"""

from __future__ import annotations

import threading

import websockets as _websockets
import websockets.asyncio.server as _ws_server
from viser import _messages as vm
from viser.infra import _infra

from app.api.security import OriginPolicy
from app.ui import page

_policies: dict[int, OriginPolicy] = {}
_lock = threading.Lock()


def register_policy(port: int, policy: OriginPolicy) -> None:
    with _lock:
        _policies[int(port)] = policy


def unregister_policy(port: int) -> None:
    with _lock:
        _policies.pop(int(port), None)


def _policy_for(port: int) -> OriginPolicy:
    with _lock:
        return _policies.get(int(port)) or OriginPolicy("127.0.0.1")


def verdict(request_headers, local_address) -> tuple[int, str] | None:
    """The policy's answer for one request (headers: a websockets Headers object)."""
    local, port = (local_address[0], local_address[1]) if local_address else (None, 0)
    hosts, origins = request_headers.get_all("Host"), request_headers.get_all("Origin")
    if len(hosts) > 1 or len(origins) > 1:
        return 400, "one Host and at most one Origin header"
    return _policy_for(port).check(hosts[0] if hosts else None, origins[0] if origins else None, int(port), local)


def _guarded_request(inner):
    def process_request(connection, request):
        v = verdict(request.headers, connection.local_address)
        if v is not None:
            return connection.respond(v[0], v[1] + "\n")
        resp = inner(connection, request) if inner is not None else None
        if resp is not None:  # the page itself: riskspace's title (app.ui.page)
            resp = page.rewrite(resp, connection.local_address[1] if connection.local_address else 0)
        return resp

    process_request.riskspace_guard = True
    return process_request


MAX_INCOMING_BYTES = 1 << 20  # viser allows 50 MB per browser message (renders, uploads: this UI uses neither)


def _guarded_serve(handler, *args, process_request=None, **kwargs):
    kwargs["max_size"] = min(kwargs.get("max_size") or MAX_INCOMING_BYTES, MAX_INCOMING_BYTES)
    return _ws_server.serve(handler, *args, process_request=_guarded_request(process_request), **kwargs)


class _Delegate:
    def __init__(self, target, **overrides):
        self._target = target
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(self._target, name)


_STAND_IN = _Delegate(_websockets, asyncio=_Delegate(_websockets.asyncio, server=_Delegate(_ws_server, serve=_guarded_serve)))


def install() -> None:
    """Idempotent; done at import. Affects viser's infra module only."""
    if not isinstance(_infra.websockets, _Delegate):
        _infra.websockets = _STAND_IN


def check_installed() -> None:
    if _infra.websockets is not _STAND_IN:
        raise RuntimeError("the UI's Origin/Host guard is not installed in viser's websocket server "
                           "(viser changed?): refusing to serve the UI unguarded")


def self_test(host: str, port: int, timeout_s: float = 5.0) -> None:
    """Ask the running server, over its own socket, for a page with a foreign Host: the guard
    answers 421. Anything else (a viser that no longer goes through the stand-in) raises."""
    import http.client

    target = {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1", "[::]": "::1"}.get(host, host.strip("[]"))
    conn = http.client.HTTPConnection(target, port, timeout=timeout_s)
    try:
        conn.putrequest("GET", "/", skip_host=True)
        conn.putheader("Host", f"guard-self-test.invalid:{port}")
        conn.endheaders()
        status = conn.getresponse().status
    finally:
        conn.close()
    if status != 421:
        raise RuntimeError(f"the UI's Origin/Host guard did not answer on port {port} (HTTP {status}): "
                           "refusing to serve the UI unguarded")


install()


# ---------------------------------------------------------------------------- messages
SERVER_LEVEL_SAFE = ()  # message types a locked browser may still send at server level (none)
ALWAYS_DROPPED = (vm.ShareUrlRequest,)


def install_message_filter(server, may_change, allowed_uuids=lambda: (), on_refused=None) -> None:
    """``may_change(client_id) -> bool``; ``allowed_uuids()``: shared widgets every browser may use
    (STOP); ``on_refused(client_id, message)`` is told about each dropped message."""
    ws = server._websock_server
    inner = ws._handle_incoming_message
    gui = server.gui

    async def filtered(client_id, message):
        if isinstance(message, ALWAYS_DROPPED):
            return
        if isinstance(message, vm.GuiUpdateMessage):
            if set(message.updates) != {"value"}:
                return  # browsers only ever send a value; other props are the server's
            handle = gui._gui_input_handle_from_uuid.get(message.uuid)
            if handle is None:
                return await inner(client_id, message)  # not a shared widget: nothing to apply here
            if message.uuid in allowed_uuids():
                return await inner(client_id, message)
            # viser runs no callbacks for a browser before its first camera message, but would
            # still store and broadcast its value: such a value is never a change anyone made
            if may_change(client_id) and client_id in server.get_clients():
                return await inner(client_id, message)
            _restore(server, client_id, message.uuid, handle)
        elif may_change(client_id):
            return await inner(client_id, message)
        if on_refused is not None:
            on_refused(client_id, message)

    ws._handle_incoming_message = filtered


def _restore(server, client_id, uuid, handle) -> None:
    """Tell only that browser the stored value (its control shows what it tried until then)."""
    client = server.get_clients().get(client_id)
    if client is None:
        return
    try:
        client._websock_connection.queue_message(vm.GuiUpdateMessage(uuid, {"value": handle._impl.value}))
    except Exception:  # noqa: BLE001 - the browser may have gone
        pass


def show_read_only(server, client, read_only: bool, skip=()) -> int:
    """Show (to ``client`` only) every shared input except ``skip`` as disabled, or enabled again.
    Cosmetic: the filter above is what enforces it. Returns how many were sent."""
    n = 0
    for uuid, handle in list(server.gui._gui_input_handle_from_uuid.items()):
        if uuid in skip or handle._impl.removed or getattr(handle._impl.props, "disabled", False):
            continue
        try:
            client._websock_connection.queue_message(vm.GuiUpdateMessage(uuid, {"disabled": bool(read_only)}))
            n += 1
        except Exception:  # noqa: BLE001 - the browser has gone
            return n
    return n


def peer(server, client_id) -> dict:
    """What the handshake said about a browser: its address, Origin and Host (empty when gone)."""
    conn = server._websock_server._live_connections.get(client_id)
    if conn is None:
        return {}
    try:
        headers = conn.request.headers
        return {"address": conn.remote_address[0] if conn.remote_address else None,
                "origin": headers.get("Origin"), "host": headers.get("Host")}
    except Exception:  # noqa: BLE001
        return {}
