"""The API's documentation offline, and a typed body for every route, over real loopback HTTP.

``/docs`` must work on a machine without internet (a lab's robot PC): the HTML names no external
URL, its assets load from this server, and in a real headless Chromium that may reach nothing but
loopback the Swagger UI renders every operation. Every route with a body has a pydantic model in
``/openapi.json``.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest

from app.api.server import ApiServer, create_app
from app.runtime import params as P
from app.runtime.engine import Engine, EngineConfig

CHROMIUM = "/usr/bin/chromium"
EXTERNAL = re.compile(r"""(?:https?:)?//[A-Za-z0-9.-]+""")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    eng = Engine(EngineConfig(rate_hz=500, realtime=False, scenario="exp2", source="sim:exp2"))
    srv = ApiServer(create_app(eng, tmp_path_factory.mktemp("rec")), "127.0.0.1", 0).start()
    yield srv
    srv.stop()


def _assets(html: str) -> list[str]:
    return re.findall(r"""(?:src|href)=["']([^"']+)["']""", html)


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_html_names_no_external_url_and_its_assets_load_over_loopback(api, page):
    r = httpx.get(api.url + page)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    assert not EXTERNAL.findall(r.text), EXTERNAL.findall(r.text)
    assets = _assets(r.text)
    assert any(a.endswith(".js") for a in assets), assets
    for a in assets:
        got = httpx.get(api.url + a)
        assert got.status_code == 200 and len(got.content) > 1000, (a, got.status_code)
    if page == "/docs":
        assert any(a.endswith(".css") for a in assets)
        assert "/openapi.json" in r.text


def test_every_body_has_a_model_in_the_schema(api):
    spec = httpx.get(api.url + "/openapi.json").json()
    schemas = spec["components"]["schemas"]
    bodies = {}
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            if method in ("post", "put", "patch"):
                assert "requestBody" in op, f"{method.upper()} {path} has no request body schema"
                ref = op["requestBody"]["content"]["application/json"]["schema"]["$ref"]
                name = ref.rsplit("/", 1)[1]
                assert ref == f"#/components/schemas/{name}" and schemas[name]["properties"], (path, ref)
                bodies[(method, path)] = schemas[name]
    assert {("patch", "/api/params"), ("post", "/api/skeleton"), ("post", "/api/run")} <= set(bodies)
    params = bodies[("patch", "/api/params")]
    assert set(params["properties"]) == set(P.SPECS) and params["additionalProperties"] is False
    for name, s in P.SPECS.items():
        prop = params["properties"][name]
        if s.kind == "float":
            assert prop["type"] == "number" and prop["minimum"] == s.lo and prop["maximum"] == s.hi, name
        elif s.kind == "choice":
            assert prop["enum"] == list(s.choices), name
        else:
            assert prop["type"] == "boolean", name
    frame = bodies[("post", "/api/skeleton")]
    assert set(frame["required"]) == {"schema", "t", "sensor", "units", "frame", "bodies"}
    body_ref = frame["properties"]["bodies"]["items"]["$ref"].rsplit("/", 1)[1]
    assert set(schemas[body_ref]["properties"]) == {"id", "joints"}  # the nested model resolves


def test_params_validation_is_unchanged_by_the_model(api):
    url = api.url + "/api/params"
    r = httpx.patch(url, json={"no_such_param": 1})
    assert r.status_code == 422 and r.json()["field"] == "no_such_param" and "sigma_thre" in r.json()["error"]
    r = httpx.patch(url, json={"phi": "quartic"})
    assert r.status_code == 422 and r.json()["field"] == "phi" and "paper, cubic" in r.json()["error"]
    r = httpx.patch(url, json={"k_r": True})
    assert r.status_code == 422 and r.json()["field"] == "k_r"
    r = httpx.patch(url, json=[1, 2])
    assert r.status_code == 422 and r.json()["field"] == "body"
    r = httpx.patch(url, content=b"{not json")
    assert r.status_code == 400 and r.json()["field"] == "body"
    before = httpx.get(url).json()["values"]
    r = httpx.patch(url, json={"sigma_thre": 0.02, "k_r": -1})  # one bad value: nothing changes
    assert r.status_code == 422 and r.json()["field"] == "k_r" and httpx.get(url).json()["values"] == before
    r = httpx.patch(url, content=b'{"ssm": "off", "k_r": "300"}')  # no Content-Type, strings: as before
    assert r.status_code == 200 and r.json()["values"]["ssm"] is False and r.json()["values"]["k_r"] == 300.0
    r = httpx.patch(url, json={"ssm": True, "k_r": 400})
    assert r.status_code == 200


def test_swagger_ui_renders_offline_in_a_real_browser(api):
    """Chromium may reach loopback only: every request elsewhere is refused and recorded."""
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip(f"browser tests need Debian's Chromium at {CHROMIUM}")
    sync_api = pytest.importorskip("playwright.sync_api")
    spec = httpx.get(api.url + "/openapi.json").json()
    n_ops = sum(1 for ops in spec["paths"].values() for m in ops if m in ("get", "post", "patch", "put", "delete"))
    outside, loaded = [], []

    def gate(route):
        host = urlparse(route.request.url).hostname
        if host in ("127.0.0.1", "localhost") or route.request.url.startswith("data:"):
            loaded.append(route.request.url)
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium"),
                                     headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.route("**/*", gate)
            page.goto(api.url + "/docs")
            page.wait_for_selector(".opblock", timeout=60_000)
            page.wait_for_function(f"document.querySelectorAll('.opblock').length >= {n_ops}", timeout=30_000)
            assert "riskspace" in page.inner_text(".info")
        finally:
            browser.close()
    assert not outside, outside
    assert any(u.endswith("swagger-ui-bundle.js") for u in loaded) and any(u.endswith("/openapi.json") for u in loaded)
