"""The Starlette app of ``mambaplace serve`` and the uvicorn server that runs it.

Routes: ``GET /`` (the page; its script and style under ``/static/``, read once from the
package), ``POST /api/localize``, ``GET /api/map``, ``GET /api/queries?n=``, ``GET /healthz``.
Every error is JSON ``{"error": "<one line>"}`` with its status: 400 a body that is not JSON,
404 / 405 an unknown route or method, 413 a body over ``MAX_BODY_BYTES`` (refused on its
``Content-Length`` or once that much has streamed in), 421 a ``Host`` the server does not answer for, 422 a field out of its bounds
(``service.Service.parse``), 500 anything that fails inside (logged with its traceback to the
server's stderr, never sent).
"""

from __future__ import annotations

import ipaddress
import json
import signal
import socket
import sys
import traceback
from importlib import resources
from typing import Optional

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Route

from mambaplace_jax.errors import UserError, one_line
from mambaplace_jax.serve.service import MAX_BODY_BYTES, RequestError, Service, parse_count

# the page's own files (package data): URL path -> (file, media type)
STATIC = {"/": ("index.html", "text/html; charset=utf-8"),
          "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/static/style.css": ("style.css", "text/css; charset=utf-8")}
# The page loads nothing from elsewhere, and this says so to the browser.
PAGE_HEADERS = {"Content-Security-Policy": "default-src 'self'; img-src 'self' data:",
                "X-Content-Type-Options": "nosniff", "Cache-Control": "no-cache"}
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def _json(obj, status: int = 200, headers: Optional[dict] = None) -> Response:
    # json.dumps as `mambaplace localize --json` prints it (ASCII, no NaN)
    return Response(json.dumps(obj, allow_nan=False), status, headers,
                    media_type="application/json")


def _error(status: int, message: str) -> Response:
    return _json({"error": message}, status)


async def read_body(request: Request) -> bytes:
    """The request body, at most ``MAX_BODY_BYTES`` (``RequestError`` 413 beyond)."""
    too_large = RequestError(413, f"the body is larger than {MAX_BODY_BYTES} bytes")
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > MAX_BODY_BYTES:
        raise too_large
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > MAX_BODY_BYTES:
            raise too_large
        chunks.append(chunk)
    return b"".join(chunks)


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def create_app(service: Service, *, allowed_hosts: Optional[tuple[str, ...]] = None
               ) -> Starlette:
    """The app over ``service``. ``allowed_hosts``: the ``Host`` names it answers (None: any);
    ``cli_serve`` gives the loopback names when it binds a loopback address, so that a web page
    elsewhere cannot reach it through a DNS name rebound to 127.0.0.1."""
    files = resources.files("mambaplace_jax.serve") / "static"
    static = {path: (files.joinpath(name).read_bytes(), media)
              for path, (name, media) in STATIC.items()}
    map_body = json.dumps(service.map, allow_nan=False, separators=(",", ":"))

    def endpoint(handler):
        """The handler's answer; a refusal or a failure as a JSON error."""
        async def run(request: Request) -> Response:
            if allowed_hosts is not None and request.url.hostname not in allowed_hosts:
                return _error(421, f"this server answers for {', '.join(allowed_hosts)} only")
            try:
                return await handler(request)
            except RequestError as e:
                return _error(e.status, str(e))
            except Exception as e:  # a bug or a model failure: the request fails, not the server
                service.log(f"{request.method} {request.url.path} failed:\n"
                            + traceback.format_exc().rstrip())
                detail = one_line(e, 300) if isinstance(e, UserError) else type(e).__name__
                return _error(500, f"internal error ({detail}); the server log has the details")
        return run

    async def page(request: Request) -> Response:
        body, media = static[request.url.path]
        return Response(body, media_type=media, headers=PAGE_HEADERS)

    async def localize(request: Request) -> Response:
        raw = await read_body(request)
        try:
            body = json.loads(raw)
        except (ValueError, RecursionError) as e:  # UnicodeDecodeError is a ValueError
            raise RequestError(400, f"the body is not JSON ({one_line(e, 120)})") from None
        text, top_k = service.parse(body)
        out, warnings, seconds = await run_in_threadpool(service.localize, text, top_k)
        headers = {"Server-Timing": f"model;dur={seconds * 1e3:.1f}"}
        if warnings:
            headers["X-Localize-Warnings"] = json.dumps(warnings)[:4000]
        return _json(out, headers=headers)

    async def no_icon(request: Request) -> Response:
        return Response(status_code=204)

    async def map_(request: Request) -> Response:
        return Response(map_body, media_type="application/json")

    async def queries(request: Request) -> Response:
        return _json(service.queries(parse_count(request.query_params.get("n"))))

    async def health(request: Request) -> Response:
        return _json(service.health())

    async def http_error(request: Request, exc: HTTPException) -> Response:
        messages = {404: f"no such route: {request.url.path[:200]}",
                    405: f"{request.method} is not allowed on {request.url.path[:200]}"}
        return _json({"error": messages.get(exc.status_code, str(exc.detail))}, exc.status_code,
                     headers=exc.headers)

    routes = [Route(p, endpoint(page), methods=["GET"]) for p in STATIC]
    routes += [Route("/api/localize", endpoint(localize), methods=["POST"]),
               Route("/api/map", endpoint(map_), methods=["GET"]),
               Route("/api/queries", endpoint(queries), methods=["GET"]),
               Route("/healthz", endpoint(health), methods=["GET"]),
               Route("/favicon.ico", endpoint(no_icon), methods=["GET"])]
    return Starlette(routes=routes, exception_handlers={HTTPException: http_error})


class _Stop(BaseException):
    """SIGINT / SIGTERM: the server has shut down (uvicorn re-raises the signal after it), or
    the signal came while loading. A BaseException, as KeyboardInterrupt: libraries' ``except
    Exception`` must not swallow it."""


def _raise_stop(signum, frame):
    raise _Stop(signal.Signals(signum).name)


def _bind(host: str, port: int) -> socket.socket:
    if not 0 <= port <= 65535:
        raise UserError(f"--port must be in 0..65535 (0: any free port), got {port}")
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                                          flags=socket.AI_PASSIVE)[0]
        sock = socket.socket(family, kind, proto)
    except OSError as e:
        raise UserError(f"cannot listen on {host} ({e.strerror or e}); choose another --host"
                        ) from None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
    except OSError as e:
        sock.close()
        raise UserError(f"cannot listen on {host} port {port} ({e.strerror or e}); choose "
                        "another --host / --port") from None
    return sock


def serve(service: Service, sock: socket.socket) -> int:
    """Serve on the bound ``sock`` until SIGINT / SIGTERM; prints the URL first (the real port
    for ``--port 0``)."""
    import uvicorn

    host, port = sock.getsockname()[:2]
    loopback = is_loopback(host)
    if not loopback:
        service.log(f"warning: listening on {host}: anyone who can reach it can query the model "
                    "(there is no authentication)")
    app = create_app(service, allowed_hosts=LOOPBACK_NAMES if loopback else None)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off",
                            limit_concurrency=256, timeout_graceful_shutdown=5)
    sock.listen(2048)  # before the URL is printed: a client that reads it can connect
    shown = f"[{host}]" if ":" in host else host
    print(f"mambaplace serve: http://{shown}:{port}/ (map {service.map['map']}, split "
          f"{service.data.split}, {service.data.num_cells} cells; Ctrl-C stops it)", flush=True)
    try:
        uvicorn.Server(config).run(sockets=[sock])
    except _Stop as e:
        service.log(f"stopped ({e})")
    return 0


def cli_serve(args) -> int:
    """``mambaplace serve``: bind the port (a port in use fails at once), load the model and the
    map once, then serve them."""
    from pathlib import Path

    from mambaplace_jax.eval.localize import Localizer

    sock = _bind(args.host, args.port)
    # after the bind: a refused port must leave the caller's handlers as they were
    previous = {s: signal.signal(s, _raise_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        loc = Localizer.from_workdir(args.workdir,
                                     warn=lambda m: print(f"mambaplace serve: warning: {m}",
                                                          file=sys.stderr, flush=True))
        loc.index(args.map, args.split, path=getattr(args, "index", None))
        service = Service(loc, name=Path(args.map).absolute().name, top_k=args.top_k)
        service.warm_up()
        return serve(service, sock)
    except _Stop as e:
        print(f"mambaplace serve: stopped ({e})", file=sys.stderr, flush=True)
        return 0
    finally:
        sock.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
