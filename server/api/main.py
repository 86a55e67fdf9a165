"""The FastAPI application: a thin, stateless gateway to the coaching service.

``create_app(settings)`` builds the app; its lifespan opens one zenoh client session. Every
REST call becomes one RPC on ``coach/service/<sid>/rpc`` (non-blocking, ``server.api.gateway``)
and the reply's status becomes the HTTP status. Errors are always ``{"detail": "<message>"}``
with a 4xx status (a 500 only as a logged last resort). Bodies over 1 MiB are refused with 413
before they are parsed. ``/docs`` and ``/redoc`` are served from local files (fastapi-offline),
``/metrics`` in Prometheus text format.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
from collections import Counter
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.api import metrics
from server.api.gateway import Gateway, GestureCoalescer
from server.api.hub import ApiCounters, TelemetryHub
from server.api.routers import behaviours, demonstrations, recordings, robots, service, sessions, websocket
from server.api.timeouts import BODY_TIMEOUT_S, timed_protocol
from server.wire.protocol import MAX_GESTURES, MAX_PAYLOAD_BYTES, ProtocolError, parse_json
from server.settings import Settings, get_settings

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
DASHBOARD_DIST = ROOT / "client_web" / "dist"

_NO_DASHBOARD = """<!doctype html>
<html><head><meta charset="utf-8"><title>dmp-coach</title></head>
<body style="font-family: sans-serif; max-width: 40em; margin: 3em auto">
<h1>dmp-coach API</h1>
<p>The dashboard is not built. Build it with</p>
<pre>cd client_web &amp;&amp; npm ci &amp;&amp; npm run build</pre>
<p>and restart the API. The REST API is at <a href="/docs">/docs</a>.</p>
</body></html>
"""


class BodyLimitMiddleware:
    """Every HTTP request body: at most ``limit`` bytes (413), and strict JSON (400 / 422).

    The body is read here (declared or streamed size capped), checked with the protocol's
    strict parser (no ``NaN`` / ``Infinity`` literals, which Python's ``json`` would accept;
    malformed JSON is a 400 with the parser's message) and handed on as ``application/json``.
    """

    def __init__(
        self, app, limit: int = MAX_PAYLOAD_BYTES, timeout: float = BODY_TIMEOUT_S, timeouts: Counter | None = None
    ):
        self.app = app
        self.limit = limit
        self.timeout = timeout  # the whole body within this many seconds (server.api.timeouts)
        self.timeouts = timeouts if timeouts is not None else Counter()

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "OPTIONS", "DELETE"):
            return await self.app(scope, receive, send)
        upload = demonstrations.is_upload(scope)  # a file, not JSON: its own limit, parsed by its route
        limit = demonstrations.UPLOAD_LIMIT_BYTES if upload else self.limit
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared < 0:
                    return await self._reply(send, 400, "invalid Content-Length")
                if declared > limit:
                    return await self._reply(send, 413, f"request body too large: the limit is {limit} bytes")
        chunks, size = [], 0
        deadline = asyncio.get_running_loop().time() + self.timeout
        while True:
            try:
                message = await asyncio.wait_for(receive(), deadline - asyncio.get_running_loop().time())
            except (asyncio.TimeoutError, ValueError):
                self.timeouts["body"] += 1
                return await self._reply(send, 408, f"request body not received within {self.timeout:g} s", close=True)
            if message["type"] == "http.disconnect":
                return  # the client went away: counted as 499 by RequestCounter
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return await self._reply(send, 413, f"request body too large: the limit is {limit} bytes")
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if upload:
            headers = [(k, v) for k, v in scope.get("headers", []) if k != b"content-length"]
            scope["headers"] = headers + [(b"content-length", str(len(body)).encode())]
            return await self.app(scope, _replay_once(body, receive), send)
        headers = [(k, v) for k, v in scope.get("headers", []) if k not in (b"content-type", b"content-length")]
        if body:
            try:
                parse_json(body)
            except ProtocolError as exc:
                return await self._reply(send, exc.status, str(exc))
            headers.append((b"content-type", b"application/json"))
        headers.append((b"content-length", str(len(body)).encode()))
        scope["headers"] = headers  # in place: the outer RequestCounter reads the matched route
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _reply(send, status: int, detail: str, close: bool = False) -> None:
        body = json.dumps({"detail": detail}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if close:  # the rest of an unread body must not be taken for the next request
            headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def _replay_once(body: bytes, receive):
    """An ASGI ``receive`` that gives ``body`` once, then the connection's own messages."""
    sent = False

    async def replay():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


class DashboardFiles(StaticFiles):
    """The built dashboard, each response with ``Origin-Agent-Cluster: ?1``.

    The Meshcat view is an iframe from the same host on another port: the same site, so
    Chromium runs it on the dashboard's own main thread unless one of the two origins asks to
    be origin-keyed. With the header, Meshcat draws in its own renderer process and cannot
    starve the dashboard's pointer events (measured: a drag's moves reached the page ~1 s late
    with Meshcat drawing, at once with the header; docs/architecture.md).
    """

    async def get_response(self, path: str, scope):
        response = await super().get_response(path, scope)
        response.headers["Origin-Agent-Cluster"] = "?1"
        return response


def route_template(routes, scope) -> str | None:
    """The path template of the route ``scope`` goes to (``"static"`` for a mount), or None."""
    from starlette.routing import Match

    for route in routes:
        sub = getattr(route, "original_router", None)
        if sub is not None:  # an included router
            found = route_template(sub.routes, scope)
            if found:
                return found
            continue
        match, _ = route.matches(scope)
        if match == Match.FULL:
            return getattr(route, "path", None) or "static"
    return None


class RequestCounter:
    """Counts every HTTP answer by method, route template and status (``/metrics``).

    A request refused before routing (413, 400 of ``BodyLimitMiddleware``) is looked up in
    ``router``; a path no route serves is counted as ``unmatched`` (no raw paths as labels).
    A request whose client went away before any answer was sent is counted with status 499
    (nginx's "client closed request"), not as a 500: only an answer not sent while the client
    was still there is a 500.
    """

    def __init__(self, app, counters: ApiCounters, router):
        self.app = app
        self.counters = counters
        self.router = router

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        status = [500]
        gone = [False]

        async def send_counted(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
                gone[0] = False  # an answer was sent: its status counts
            await send(message)

        async def receive_watched():
            message = await receive()
            if message["type"] == "http.disconnect" and status[0] == 500:
                gone[0] = True
            return message

        try:
            await self.app(scope, receive_watched, send_counted)
        finally:
            if gone[0]:
                status[0] = CLIENT_CLOSED
            route = scope.get("route")
            name = getattr(route, "path", None) or ("static" if route is not None else None)
            if name is None:
                name = route_template(self.router.routes, scope) or "unmatched"
            self.counters.requests[scope.get("method", "?"), name, status[0]] += 1


#: Status label of a request whose client went away before it was answered (nginx's 499).
CLIENT_CLOSED = 499


def _validation_detail(exc: RequestValidationError) -> tuple[str, list]:
    errors = []
    parts = []
    for err in exc.errors()[:20]:
        loc = [str(p) for p in err.get("loc", ())]
        msg = str(err.get("msg", "invalid"))
        errors.append({"loc": loc, "msg": msg, "type": str(err.get("type", ""))})
        if len(parts) < 5:
            parts.append(f"{'.'.join(loc) or 'body'}: {msg}")
    if len(exc.errors()) > 5:
        parts.append(f"... and {len(exc.errors()) - 5} more")
    return "; ".join(parts) or "invalid request", errors


@asynccontextmanager
async def lifespan(app: FastAPI):
    """Start-up and shutdown: one zenoh client session, the gateway, the REST gestures' coalescer
    and the telemetry hub over it (``app.state``)."""
    from server.wire.fabric import Tls, open_session

    settings = app.state.settings
    zsession = open_session(
        settings.zenoh_connect,
        user=settings.zenoh_user,
        password=settings.zenoh_password,
        tls=Tls.from_settings(settings),
    )
    app.state.gateway = Gateway(zsession)
    app.state.rest_gestures = GestureCoalescer(app.state.gateway, app.state.counters, MAX_GESTURES)
    app.state.hub = TelemetryHub(zsession, app.state.gateway, app.state.counters)
    try:
        yield
    finally:
        app.state.hub.close()
        try:
            zsession.close()
        except Exception:
            pass


async def on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    """An invalid request: 422, its first errors in one ``detail`` line and all of them in ``errors``."""
    detail, errors = _validation_detail(exc)
    return JSONResponse({"detail": detail, "errors": errors}, status_code=422)


async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    """An HTTP error: its status and headers, its detail as one string."""
    detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail, default=str)
    return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None))


async def on_error(request: Request, exc: Exception) -> JSONResponse:
    """The last resort: logged, a 500 that names the exception's type, never a traceback out."""
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)


def _add_exception_handlers(app: FastAPI) -> None:
    """Every error answered as ``{"detail": "<message>"}``."""
    app.add_exception_handler(RequestValidationError, on_validation)
    app.add_exception_handler(StarletteHTTPException, on_http)
    app.add_exception_handler(Exception, on_error)


def _add_middleware(app: FastAPI, settings: Settings) -> None:
    """The body limit, and outside it the request counter (so it counts the limit's refusals too)."""
    app.add_middleware(
        BodyLimitMiddleware,
        limit=MAX_PAYLOAD_BYTES,
        timeout=settings.api_body_timeout_s,
        timeouts=app.state.read_timeouts,
    )
    app.add_middleware(RequestCounter, counters=app.state.counters, router=app.router)


def _include_routers(app: FastAPI) -> None:
    """One router per resource (``server.api.routers``), and ``/metrics``."""
    app.include_router(service.router)
    app.include_router(robots.router)
    app.include_router(sessions.router)
    app.include_router(behaviours.router)
    app.include_router(websocket.router)
    app.include_router(metrics.router)
    app.include_router(recordings.router)
    app.include_router(demonstrations.router)


def _serve_dashboard(app: FastAPI, directory: Path) -> None:
    """The built dashboard in ``directory`` at ``/``; without it, a page that says how to build it."""
    if (directory / "index.html").exists():
        app.mount("/", DashboardFiles(directory=str(directory), html=True), name="dashboard")
    else:

        @app.get("/", response_class=HTMLResponse, include_in_schema=False)
        async def no_dashboard():
            return _NO_DASHBOARD


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API app for ``settings`` (zenoh endpoints, service id).

    Parameters
    ----------
    settings : Settings, optional
        Default: :func:`server.settings.get_settings`.

    Returns
    -------
    FastAPI
        The app; its lifespan opens the zenoh session (:func:`lifespan`).
    """
    settings = settings or get_settings()
    app = FastAPIOffline(  # Swagger UI and ReDoc from the package's files, no CDN
        title="dmp-coach",
        version="0.1.0",
        description="Coach a robot's rhythmic movement online by pointing. Changing calls need the "
        "session's coach token: `Authorization: Bearer <coach_token>`.",
        lifespan=lifespan,
        swagger_ui_parameters={"validatorUrl": None},  # no badge from an online validator
    )
    app.state.settings = settings
    app.state.counters = ApiCounters()
    app.state.read_timeouts = Counter()  # requests closed for slow headers / body (server.api.timeouts)
    _add_middleware(app, settings)
    _add_exception_handlers(app)
    _include_routers(app)
    _serve_dashboard(app, settings.dashboard_dir or DASHBOARD_DIST)
    return app


#: Kernel send buffer of every connection of the API, bytes. A fixed size (no autotuning up to
#: 4 MiB) bounds how far a slow WebSocket client can lag behind before its own queue drops
#: telemetry (~26 kB/s per socket: a few seconds instead of minutes).
SEND_BUFFER_BYTES = 64 * 1024


def listening_socket(host: str, port: int, send_buffer: int = SEND_BUFFER_BYTES) -> socket.socket:
    """A listening TCP socket whose accepted connections inherit ``send_buffer``."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer)
        sock.bind((host, port))
        sock.listen(2048)
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def serve(app: FastAPI, host: str, port: int, log_level: str = "info") -> None:
    """Run ``app`` with uvicorn on ``host:port`` until SIGINT / SIGTERM.

    WebSocket frames over 1 MiB close the socket (1009); no per-message compression (telemetry
    frames are small, and compressing each one per socket would cost CPU per watcher). One
    access-log line per request only at ``debug`` (a coach's REST stream is hundreds a second;
    ``/metrics`` counts them).
    """
    import uvicorn

    sock = listening_socket(host, port)
    settings = getattr(app.state, "settings", None) or get_settings()
    http = timed_protocol(settings.api_header_timeout_s, app.state.read_timeouts)
    config = uvicorn.Config(
        app,
        log_level=log_level.lower(),
        ws_max_size=MAX_PAYLOAD_BYTES,
        ws="websockets-sansio",
        http=http,
        ws_per_message_deflate=False,
        timeout_graceful_shutdown=3,
        access_log=log_level.lower() in ("debug", "trace"),
    )
    try:
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        sock.close()
