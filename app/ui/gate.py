"""Who may do what in the live UI, decided on the server per browser (viser client id).

:class:`Gate` holds the token and the set of unlocked browsers; :mod:`app.ui.guard` drops the
messages of the others before viser applies them, :class:`~app.ui.app.UiServer` asks it before
arming and before any change.
"""

from __future__ import annotations

import threading


class Gate:
    """Who may do what, decided on the server per browser (viser client id).

    A token always exists (``serve`` prints it). Arming the drives always needs the browser to be
    unlocked with it — on loopback too, where the confirmation offers the token to a same-origin
    loopback browser so local use stays one click. With ``lock_changes`` (bound beyond loopback)
    every change needs an unlocked browser; :func:`app.ui.guard.install_message_filter` drops the
    changes of the others before viser stores or broadcasts them. STOP stays open to everyone."""

    def __init__(self, token: str, lock_changes: bool):
        if not token:
            raise ValueError("the UI gate needs a token")
        self.token = token
        self.lock_changes = bool(lock_changes)
        self._ok: set[int] = set()
        self._lock = threading.Lock()

    @property
    def active(self) -> bool:  # changes need the token
        return self.lock_changes

    def may_change(self, client_id) -> bool:
        if not self.lock_changes:
            return True
        with self._lock:
            return client_id in self._ok

    def may_arm(self, client_id) -> bool:
        with self._lock:
            return client_id in self._ok

    def allowed(self, event) -> bool:
        if event.client_id is None:  # a write made from Python, not a browser
            return True
        return self.may_change(event.client_id)

    def check(self, typed: str) -> bool:
        import hmac

        return hmac.compare_digest(str(typed).strip().encode(), self.token.encode())

    def unlock(self, client_id: int, typed: str) -> bool:
        if self.check(typed):
            with self._lock:
                self._ok.add(client_id)
            return True
        return False

    def forget(self, client_id: int):
        with self._lock:
            self._ok.discard(client_id)
