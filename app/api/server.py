"""HTTP API (DESIGN §5) on FastAPI: JSON in and out, OpenAPI at ``/openapi.json`` and ``/docs``.

``/docs`` (Swagger UI) and ``/redoc`` work offline: their scripts and styles come from the
fastapi-offline package, served by this server (``/static-offline-docs/``), never from a CDN.
Every route with a body has a pydantic model in the schema (``components/schemas``);
``PATCH /api/params`` and ``POST /api/skeleton`` read theirs raw and validate with the model
(:data:`ParamsPatch`, each field checked by :func:`app.runtime.params.validate_one`) or the
intake (:class:`SkeletonFrame` documents what ``parse_frame`` checks).

Errors are 4xx with ``{"error": message, "field": name}`` and leave the state unchanged.

* In front of every route (:class:`~app.api.security.GuardMiddleware`): ``Host`` must name this
  server (DNS rebinding: 421), a browser's ``Origin`` must be its own (403), bodies are at most
  64 kB (``/api/skeleton``: 1 MB; 413).
* The token (``Authorization: Bearer TOKEN`` or ``X-Riskspace-Token: TOKEN``; ``serve`` reads it
  from ``RISKSPACE_TOKEN`` or generates and prints it): arming the drives always needs it
  (``arm_token``); bound beyond loopback every mutating route needs it (``token``).
* While the drives are armed, what would move the real arm hard is refused with 409 "disarm
  first" and changes nothing: ``run`` reset and step, ``scenario``, a new ``task`` or
  ``controller``. ``step`` takes at most 10 000 ticks.
* Unknown fields are refused (422); recording names are letters, digits, ``_ . -`` and cannot
  leave the recordings folder; ``/api/skeleton`` needs ``Content-Type: application/json`` (415).
"""

from __future__ import annotations

import hmac
import json
import re
import socket
import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import uvicorn
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi_offline import FastAPIOffline
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, create_model

from app import __version__
from app.api.security import GuardMiddleware, OriginPolicy, is_loopback  # noqa: F401 - is_loopback: cli
from app.errors import ParamError, RiskspaceError
from app.runtime import params as P
from app.skeleton.format import FrameError
from app.skeleton.sources import ApiSource

NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")  # fullmatch: "$" would let a trailing newline through
MAX_BODY = 64 * 1024
MAX_SKELETON_BODY = 1024 * 1024
MAX_STEPS = 10_000
DISARM_FIRST = "the drives are armed: disarm first"
ARMED_PARAMS = ("task", "controller")


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ScenarioBody(_Body):
    name: str = Field(max_length=64, description="a scenario from GET /api/scenarios (refused while the drives are armed)")


class RunBody(_Body):
    action: Literal["start", "pause", "reset", "step"] = Field(description="reset and step are refused while the drives are armed")
    steps: int | None = Field(default=None, ge=1, le=MAX_STEPS, description=f"ticks for action=step (1..{MAX_STEPS})")


class RecordingBody(_Body):
    action: Literal["start", "stop"] = "start"
    name: str | None = Field(default=None, max_length=69, description="file name (letters, digits, _ . -, at most 64), .mcap added")


class DrivesBody(_Body):
    action: Literal["arm", "disarm", "estop"] = Field(description="arm needs the token, always")


def _param_field(name: str, spec: P.Spec):
    """One parameter as a typed, documented field, validated by :func:`app.runtime.params.validate_one`
    (the same check and message as ``--set`` and the UI; ParamError names the field)."""
    kind = {"float": float, "bool": bool, "choice": Literal[spec.choices] if spec.choices else str}[spec.kind]
    extra = {"ge": spec.lo, "le": spec.hi} if spec.kind == "float" else {}
    unit = f" [{spec.unit}]" if spec.unit else ""
    check = BeforeValidator(lambda v, _name=name: P.validate_one(_name, v))
    return Annotated[kind, check], Field(default=None, description=f"{spec.help}{unit}; default {spec.default}", **extra)


ParamsPatch = create_model(
    "ParamsPatch", __base__=_Body, __doc__="Any of GET /api/params's names with a new value; the others keep theirs. "
    "Unknown names and out-of-range values: 422 naming the field, nothing changed.",
    **{name: _param_field(name, spec) for name, spec in P.SPECS.items()})


class SkeletonBody(_Body):
    id: int = Field(description="the sensor's body (person) id")
    joints: list[list[float]] = Field(description="per joint [x, y, z, confidence 0|1|2] in the frame's units, "
                                                  "the sensor's joint count and order")


class SkeletonFrame(_Body):
    """One ``skel/1`` frame (README: Feeding a live Kinect), at most 1 MB. Validated, ordered per
    sensor and counted by the intake (:func:`app.skeleton.format.parse_frame`), not by this model:
    a refused frame is 400 naming its reason."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    schema_: Literal["skel/1"] = Field(alias="schema")
    t: float = Field(description="the sensor's time stamp [s], increasing per sensor")
    sensor: Literal["kinect_v1", "kinect_v2", "azure_kinect"]
    units: Literal["m", "mm"]
    frame: Literal["camera", "robot"] = Field(description="camera: moved by serve --camera's extrinsics")
    bodies: list[SkeletonBody]


RAW_BODIES = {"/api/params": ParamsPatch, "/api/skeleton": SkeletonFrame}  # bodies the routes read raw (own checks)


def _raw_body(model) -> dict:
    return {"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}}


def _add_raw_body_schemas(app: FastAPI) -> None:
    """Put the models of :data:`RAW_BODIES` into the OpenAPI components their routes refer to."""
    build = app.openapi

    def openapi():
        if app.openapi_schema is None:
            spec = build()
            schemas = spec.setdefault("components", {}).setdefault("schemas", {})
            for model in RAW_BODIES.values():
                js = model.model_json_schema(ref_template="#/components/schemas/{model}", by_alias=True)
                schemas.update(js.pop("$defs", {}))
                schemas[model.__name__] = js
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi


class ApiError(Exception):
    def __init__(self, status: int, message: str, field: str | None = None):
        super().__init__(message)
        self.status, self.message, self.field = status, message, field


def create_app(engine, recordings_dir: Path, token: str | None = None, drives=None, *, arm_token: str | None = None,
               host: str = "127.0.0.1", allow_origins=(), allow_hosts=()):
    """The API around one engine, behind its guard (an ASGI app).

    ``token``: every mutating route needs it (None: no auth, loopback only); ``arm_token``:
    arming needs it (defaults to ``token``; ``serve`` always sets one); ``host``: the bound
    address, ``allow_origins``/``allow_hosts``: beyond the server's own (:mod:`app.api.security`)."""
    recordings_dir = Path(recordings_dir)
    arm_token = arm_token if arm_token is not None else token
    policy = OriginPolicy(host, allow_origins, allow_hosts)
    api_source = ApiSource(lambda frame, _received: engine.push_frame(frame, "api"), engine.rejects)
    # /docs and /redoc from the Swagger UI / ReDoc files inside the fastapi-offline package: no CDN
    app = FastAPIOffline(title="riskspace", version=__version__, swagger_ui_parameters={"validatorUrl": None},
                         description="Risk-space virtual impedance control server: state, parameters, scenarios, skeletons, recordings, drives.")
    _add_raw_body_schemas(app)

    @app.exception_handler(ApiError)
    async def _api_error(_req, exc: ApiError):
        return JSONResponse(status_code=exc.status, content={"error": exc.message, "field": exc.field})

    @app.exception_handler(RequestValidationError)
    async def _validation(_req, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {}
        loc = [str(x) for x in first.get("loc", ()) if x != "body"]
        field = ".".join(loc) or "body"
        kind = first.get("type")
        cause = (first.get("ctx") or {}).get("error")
        if isinstance(cause, ParamError):  # the parameters' own validation (validate_one): its message
            return JSONResponse(status_code=422, content={"error": str(cause), "field": cause.field})
        msg = first.get("msg", "invalid")
        if kind == "extra_forbidden":
            msg = "unknown field" + (f"; known: {', '.join(P.SPECS)}" if _req.url.path == "/api/params" else "")
        return JSONResponse(status_code=422, content={"error": f"{field}: {msg}", "field": field})

    def _token_ok(request: Request, want: str) -> bool:
        got = request.headers.get("x-riskspace-token") or ""
        bearer = request.headers.get("authorization", "")
        if bearer.lower().startswith("bearer "):
            got = got or bearer[7:].strip()
        return hmac.compare_digest(got.encode(), want.encode())

    def auth(request: Request):
        if token is not None and not _token_ok(request, token):
            raise ApiError(401, "this server is bound beyond loopback: send the token (Authorization: Bearer TOKEN)", "token")

    def armed() -> bool:
        if drives is None:
            return False
        try:
            return bool(getattr(drives, "armed", False))
        except Exception:  # noqa: BLE001 - a dead port: the interlocks disarm
            return False

    def refuse_if_armed(what: str, field: str):
        if armed():
            raise ApiError(409, f"{what}: {DISARM_FIRST} (it would move the real arm)", field)

    def call(fn, *a, **kw):
        try:
            return fn(*a, **kw)
        except ParamError as exc:
            raise ApiError(422, str(exc), exc.field) from exc
        except RiskspaceError as exc:
            raise ApiError(409, str(exc)) from exc

    @app.get("/api/health")
    def health():
        snap = engine.snapshot()
        return {"status": "ok", "version": __version__, "tick": snap.get("tick"), "t_s": snap.get("t_s"),
                "loop_alive": engine.loop_alive, "time": time.time()}

    @app.get("/api/state")
    def state():
        # the snapshot is plain JSON types already: serialise it once (FastAPI's generic encoder
        # walked it for 281 us per request; json.dumps takes ~80 us), strict JSON as before
        snap = engine.snapshot()  # app.runtime.contracts.Snapshot; its wire form carries "tick"
        return Response(json.dumps({} if snap is None else snap.to_json(), allow_nan=False), media_type="application/json")

    @app.get("/api/params")
    def get_params():
        return {"values": dict(engine.params), "specs": P.describe()}

    @app.patch("/api/params", dependencies=[Depends(auth)], openapi_extra=_raw_body(ParamsPatch))
    async def patch_params(request: Request):
        try:  # any Content-Type, as before the model existed
            raw = json.loads(await request.body())
        except ValueError as exc:
            raise ApiError(400, f"body is not JSON: {exc}", "body") from exc
        try:
            body = ParamsPatch.model_validate(raw).model_dump(exclude_unset=True)
        except ValidationError as exc:
            raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]) from exc
        current = dict(engine.params)
        moving = [k for k in ARMED_PARAMS if k in body and body[k] != current.get(k)]
        if moving:
            refuse_if_armed(", ".join(moving), moving[0])
        values = call(engine.set_params, body)
        return {"values": values}

    @app.get("/api/scenarios")
    def scenarios():
        from app.sim.scenarios import list_scenarios

        return {"current": engine.scenario_name, "scenarios": list_scenarios()}

    @app.post("/api/scenario", dependencies=[Depends(auth)])
    def scenario(body: ScenarioBody):
        refuse_if_armed(f"scenario {body.name}", "name")
        return call(engine.load_scenario, body.name)

    @app.post("/api/run", dependencies=[Depends(auth)])
    def run(body: RunBody):
        if body.action in ("reset", "step"):
            refuse_if_armed(body.action, "action")
        return call(engine.run_action, body.action, body.steps)

    @app.post("/api/skeleton", dependencies=[Depends(auth)], openapi_extra=_raw_body(SkeletonFrame))
    async def skeleton(request: Request):
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise ApiError(415, "Content-Type must be application/json", "content-type")
        raw = await request.body()
        try:  # validated, ordered (t per sensor) and counted like every other source
            frame = api_source.push(raw)
        except FrameError as exc:
            raise ApiError(400, str(exc), exc.reason) from exc
        return {"accepted": True, "bodies": len(frame.bodies)}

    @app.get("/api/recordings")
    def list_recordings():
        files = sorted(recordings_dir.glob("*.mcap")) if recordings_dir.exists() else []
        return {"dir": str(recordings_dir), "current": engine.recording_status(),
                "recordings": [{"name": f.name, "bytes": f.stat().st_size} for f in files]}

    @app.post("/api/recordings", dependencies=[Depends(auth)])
    def recordings(body: RecordingBody):
        if body.action == "stop":
            return call(engine.stop_recording)
        name = body.name or time.strftime("run-%Y%m%d-%H%M%S")
        if name.endswith(".mcap"):
            name = name[:-5]
        if not NAME_RE.fullmatch(name) or ".." in name:
            raise ApiError(422, "name: letters, digits, '_', '.', '-' only (at most 64), no path", "name")
        recordings_dir.mkdir(parents=True, exist_ok=True)
        path = (recordings_dir / f"{name}.mcap").resolve()
        if path.parent != recordings_dir.resolve():
            raise ApiError(422, "name: must stay inside the recordings folder", "name")
        if path.exists():
            raise ApiError(409, f"{path.name} exists already", "name")
        return call(engine.start_recording, path)

    @app.get("/api/report")
    def report():
        rep = engine.report()
        if drives is not None:  # what the drives were told vs what the engine commanded (issue 8: 0)
            rep["streamer_clipped_steps"] = int(drives.status().get("clipped_steps", 0))
        return rep

    @app.get("/api/drives")
    def drives_state():
        if drives is None:
            return {"configured": False, "armed": False, "state": "not configured (serve --drives FILE.toml)"}
        return drives.status()

    @app.post("/api/drives", dependencies=[Depends(auth)])
    def drives_cmd(body: DrivesBody, request: Request):
        if body.action == "arm" and arm_token is not None and not _token_ok(request, arm_token):
            raise ApiError(401, "arming the drives needs the token printed at start (Authorization: Bearer TOKEN)", "token")
        if drives is None:
            if body.action == "arm":
                raise ApiError(409, "no drives configured: start the server with --drives FILE.toml", "action")
            return {"configured": False, "armed": False}
        return call(getattr(drives, body.action))

    guarded = GuardMiddleware(app, policy, max_body=MAX_BODY, route_max_body={"/api/skeleton": MAX_SKELETON_BODY})
    guarded.fastapi = app  # the FastAPI app behind the guard (routes, OpenAPI)
    return guarded


class ApiServer:
    """uvicorn in a daemon thread; ``port`` 0 picks a free port (read ``.port`` after start)."""

    def __init__(self, app, host: str = "127.0.0.1", port: int = 8000):
        self._server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="off"))
        self.host = host
        self.port = port
        self._sock = None
        self._thread = None

    def start(self, timeout_s: float = 10.0) -> "ApiServer":
        # bind here, in the caller's thread, so a busy port is a clear error and not a dead thread
        fam = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        # proto IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY only on such sockets' connections, and
        # without it a keep-alive client waits ~40 ms (delayed ACK) for every answer after the first
        sock = socket.socket(fam, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise RiskspaceError(f"the API could not start on {self.host}:{self.port}: {exc.strerror or exc}") from exc
        self._sock = sock
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]}, name="api", daemon=True)
        self._thread.start()
        t0 = time.monotonic()
        while not self._server.started:
            if not self._thread.is_alive():
                raise RiskspaceError(f"the API could not start on {self.host}:{self.port} (port in use?)")
            if time.monotonic() - t0 > timeout_s:
                raise RiskspaceError("the API did not start in time")
            time.sleep(0.01)
        self.port = sock.getsockname()[1]
        return self

    def stop(self):
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(5.0)
        if self._sock is not None:
            self._sock.close()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"
