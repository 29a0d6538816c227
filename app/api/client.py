"""A small Python client of the HTTP API (used by the tests; handy in scripts).

    from app.api.client import Client
    c = Client("http://127.0.0.1:8000")
    c.scenario("walkby"); c.run("start"); print(c.state()["region"])
    c.set_params(sigma_thre=0.05)

``token`` (printed by ``riskspace serve``, or ``RISKSPACE_TOKEN``) is sent with every request as
``Authorization: Bearer TOKEN``: arming the drives always needs it, and every change does when the
server is bound beyond loopback. The client sends no ``Origin`` (it is not a browser), so the
server's Origin check lets it through; its ``Host`` is the URL's.
"""

from __future__ import annotations

import httpx


class ApiClientError(Exception):
    def __init__(self, status: int, body: dict):
        super().__init__(f"HTTP {status}: {body.get('error', body)}")
        self.status, self.body = status, body
        self.field = body.get("field") if isinstance(body, dict) else None


class Client:
    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout_s: float = 10.0):
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=base_url, headers=headers, timeout=timeout_s)

    def close(self):
        self._http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _do(self, method: str, path: str, **kw):
        r = self._http.request(method, path, **kw)
        try:
            body = r.json()
        except ValueError:
            body = {"error": r.text}
        if r.status_code >= 400:
            raise ApiClientError(r.status_code, body)
        return body

    def health(self):
        return self._do("GET", "/api/health")

    def state(self):
        return self._do("GET", "/api/state")

    def params(self):
        return self._do("GET", "/api/params")

    def set_params(self, **changes):
        return self._do("PATCH", "/api/params", json=changes)["values"]

    def scenarios(self):
        return self._do("GET", "/api/scenarios")

    def scenario(self, name: str):
        return self._do("POST", "/api/scenario", json={"name": name})

    def run(self, action: str, steps: int | None = None):
        body = {"action": action} if steps is None else {"action": action, "steps": steps}
        return self._do("POST", "/api/run", json=body)

    def skeleton(self, frame: dict | bytes):
        if isinstance(frame, (bytes, str)):
            return self._do("POST", "/api/skeleton", content=frame, headers={"content-type": "application/json"})
        return self._do("POST", "/api/skeleton", json=frame)

    def recordings(self):
        return self._do("GET", "/api/recordings")

    def start_recording(self, name: str | None = None):
        return self._do("POST", "/api/recordings", json={"action": "start", "name": name})

    def stop_recording(self):
        return self._do("POST", "/api/recordings", json={"action": "stop"})

    def report(self):
        return self._do("GET", "/api/report")

    def drives(self):
        return self._do("GET", "/api/drives")

    def drives_action(self, action: str):
        return self._do("POST", "/api/drives", json={"action": action})
