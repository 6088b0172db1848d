"""The service's FastAPI app: :func:`create_app` wires the catalogue, the store, the run launcher, metrics,
the JSON API (:mod:`.api`), the pages (:mod:`.gallery`) and the static files together.

Safety: the interactive docs (which load scripts from a CDN) are off; ``/openapi.json`` stays. CORS is
off unless ``SHAPEMINER_CORS_ORIGINS`` names origins. Every response says ``nosniff``; pages carry a
Content-Security-Policy that allows scripts from this origin only. Errors are ``{"detail": ...}``; an
unreachable catalogue or store is a 503 and anything unexpected a 500 whose body says only that, never a
traceback, a path or a setting.

Start-up: :func:`create_app` refuses settings unfit to serve with (:func:`check_startup`): an API token that
is a placeholder (``CHANGE_ME``) or shorter than 16 characters, or any setting still holding a placeholder.
No token at all is fine: writes are then disabled.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from miner_core import __version__
from miner_core.catalogue.db import CatalogueError, open_catalogue
from miner_core.errors import ConfigError, ShapeMinerError
from miner_core.service import api, gallery
from miner_core.service.context import STATIC_DIR, ServiceContext
from miner_core.service.launcher import LaunchContext, Launcher, resolve_launcher
from miner_core.service.metrics import LatencyMiddleware, Metrics
from miner_core.settings import Settings, get_settings
from miner_core.store.base import Store
from miner_core.store.s3 import StoreError
from miner_core.store.schemes import open_store

log = logging.getLogger("shapeminer.service")

CSP = (
    "default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; connect-src 'self' blob: data:; worker-src 'self' blob:; object-src 'none'; "
    "base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)

Scope = dict[str, Any]
# database connections kept open: at least the request threads that run at once under load (the thread
# pool has 40), so that no request pays for a new PostgreSQL connection
DB_POOL = 24


class SecurityHeaders:
    """Pure ASGI middleware adding ``X-Content-Type-Options``, ``Referrer-Policy`` and, on HTML, the CSP."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(
        self, scope: Scope, receive: Callable[[], Awaitable[Any]], send: Callable[[Any], Awaitable[None]]
    ) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_headers(message: Any) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                headers += [(b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"same-origin")]
                if any(k.lower() == b"content-type" and v.startswith(b"text/html") for k, v in headers):
                    headers += [(b"content-security-policy", CSP.encode())]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_headers)


def check_startup(settings: Settings) -> None:
    """Raise :class:`ConfigError` listing :meth:`Settings.startup_problems` when there are any (a placeholder
    or short API token, a setting still holding ``CHANGE_ME``); the message names settings, never values."""
    problems = settings.startup_problems()
    if problems:
        raise ConfigError("the service will not start: " + "; ".join(problems))


def create_app(
    settings: Settings | None = None,
    *,
    factory: sessionmaker[Session] | None = None,
    store: Store | None = None,
    launcher: Launcher | None = None,
    environ: dict[str, str] | None = None,
) -> FastAPI:
    """The app over ``settings`` (default: the process's), opening its catalogue and store unless given.
    Settings unfit to serve with raise :class:`ConfigError` before anything is opened (:func:`check_startup`);
    a PostgreSQL catalogue behind the migrations raises :class:`CatalogueError` (run ``db upgrade``)."""
    st = settings or get_settings()
    check_startup(st)
    # no pre-ping: one round trip less per request; a dead connection costs one 503 (see make_engine)
    factory = factory or open_catalogue(st.database_url, pool_size=DB_POOL, pre_ping=False)
    store = store or open_store(st.store_url)
    if launcher is None:
        lctx = LaunchContext(st, factory) if environ is None else LaunchContext(st, factory, environ)
        launcher = resolve_launcher(lctx)
    holder: list[ServiceContext] = []  # the context sweeps crashed runs before each scrape (it holds the metrics)
    metrics = Metrics(factory, st.scheduled_prompt_list(), before=lambda: holder[0].sweep() if holder else None)
    app = FastAPI(
        title="Shape Miner catalogue",
        version=__version__,
        description="Query the mined shape catalogue, fetch meshes and thumbnails, watch the mining runs.",
        docs_url=None,
        redoc_url=None,
    )
    app.state.ctx = ServiceContext(st, factory, store, launcher, metrics)
    holder.append(app.state.ctx)
    app.include_router(api.router)
    app.include_router(gallery.router)
    app.mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static")

    def unavailable(request: Request, exc: Exception) -> JSONResponse:
        log.warning("%s %s: backend unavailable: %s", request.method, request.url.path, type(exc).__name__)
        return JSONResponse({"detail": "catalogue or store unavailable"}, status_code=503)

    def internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("%s %s failed", request.method, request.url.path)
        return JSONResponse({"detail": "internal error"}, status_code=500)

    for exc_type in (CatalogueError, StoreError, SQLAlchemyError):
        app.add_exception_handler(exc_type, unavailable)
    app.add_exception_handler(ShapeMinerError, internal)
    app.add_exception_handler(Exception, internal)

    origins = st.cors_origin_list()
    if origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type"])  # fmt: skip
    app.add_middleware(SecurityHeaders)
    app.add_middleware(LatencyMiddleware, metrics=metrics)
    return app
