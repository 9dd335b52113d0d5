"""The FastAPI application: ``create_app(settings) -> FastAPI``.

Start-up (lifespan): create the data dir, apply the Alembic migrations, then — in a
background thread, after the server is bound — load every imported map, build the
simulated demo site when there is none (``LAMP_DEMO_PRESET``), mark the service ready and
start the viser viewer when enabled. ``/readyz`` answers 503 until then.
"""

from __future__ import annotations

import json
import logging
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from fastapi_offline import FastAPIOffline
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .db import make_engine, make_session_factory, run_migrations
from .drain import Drain, DrainMiddleware
from .errors import ApiError, UnhandledErrorMiddleware, install_error_handlers, send_problem
from .logs import RequestIdMiddleware, set_levels
from .metrics import HttpMetricsMiddleware
from .security import install_access, require_read
from .services import Services
from .settings import Settings, load_settings

log = logging.getLogger("lamp.app")

API_DESCRIPTION = """
LAMP answers natural-language navigation goals on **implicit language maps**: per level, a
neural field F(pose) → CLIP-like embedding (a von Mises–Fisher distribution) plus a sparse
topological graph of poses. `POST /v1/query` returns the goal pose, top-k candidates, the
coarse route over the graph and the fine (refined) path, in ROS message shapes.

* Frames: the site's `map` frame, right-handed, z up, metres (REP 103/105); quaternions are
  objects `{x, y, z, w}`; every pose has `level_name` and `yaw`.
* Errors: RFC 9457 `application/problem+json` with a stable `code` (see `/problems`).
* Admin endpoints need `Authorization: Bearer <key>` (keys from `LAMP_ADMIN_KEYS`).
* Health: `/livez`, `/readyz` (503 until maps are loaded), `/healthz`; metrics: `/metrics`.

**The embedded demo site is simulated**: it is built on first start from a simulated
semantic camera (text embeddings of visible objects, occlusion and noise), not from real
images. Real sites are built from real images with open_clip. The examples below work on
the demo site once `/readyz` says ready.
"""


class BodyLimitMiddleware:
    """413 problem+json for bodies above the limit (``Content-Length`` checked up front,
    streamed bodies counted). Admin map uploads get ``max_upload_bytes``."""

    def __init__(self, app: ASGIApp, max_body: int, max_upload: int) -> None:
        self.app = app
        self.max_body = max_body
        self.max_upload = max_upload

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_upload if scope.get("path", "").startswith("/v1/admin/maps") else self.max_body
        for k, v in scope.get("headers", []):
            if k.lower() == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    n = -1
                if n > limit:
                    await send_problem(scope, send, 413, "PAYLOAD_TOO_LARGE",
                                        f"request body of {n} bytes exceeds the limit of {limit} bytes")
                    return
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise ApiError("PAYLOAD_TOO_LARGE", f"request body exceeds the limit of {limit} bytes")
            return message

        await self.app(scope, limited_receive, send)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service app. Nothing touches the disk until the app's lifespan starts."""
    settings = settings or load_settings()
    set_levels(settings.log_level)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        data_dir = settings.resolved_data_dir
        data_dir.mkdir(parents=True, exist_ok=True)
        db = make_engine(settings.sqlalchemy_url)
        run_migrations(db)
        services = Services.create(settings, db, make_session_factory(db))
        services.store.recover()  # leftovers of earlier crashes (logged, counted in /metrics)
        app.state.services = services
        if app.state.drain.install():  # SIGTERM: LAMP_DRAIN_S of 503 SHUTTING_DOWN, then uvicorn's shutdown
            log.debug("SIGTERM drains for %.1f s", settings.drain_s)
        services.start_background()
        log.info("LAMP service up on http://%s:%d (data dir %s)", settings.host, settings.port, data_dir)
        try:
            yield
        finally:
            services.shutdown()

    # Swagger UI and ReDoc assets are served by the service itself (robot networks are often
    # offline); operationIds are the route functions' names (list_sites, get_site, query, ...).
    app = FastAPIOffline(
        generate_unique_id_function=_operation_id,
        title="LAMP — implicit language map service",
        version=_version(),
        description=API_DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=[
            {"name": "query", "description": "Language goals → goal pose, coarse route, fine path."},
            {"name": "sites", "description": "Sites, levels, graph nodes/edges, heatmaps."},
            {"name": "admin", "description": "Import / replace / delete maps (Bearer key)."},
            {"name": "health", "description": "Liveness, readiness, metrics."},
        ],
    )
    app.state.settings = settings
    app.state.drain = Drain(settings.drain_s)
    install_error_handlers(app)

    from .api.routes import admin, health, pages, query, site_files, sites

    read = [Depends(require_read)]  # LAMP_READ_KEYS (open when none are set); /metrics: its own route
    from .api.routes.common import problems

    app.include_router(query.router, dependencies=read, responses=problems(401, 403, 429))
    app.include_router(sites.router, dependencies=read, responses=problems(401, 403))
    from .api.routes import viewer_link

    app.include_router(viewer_link.router)  # /v1/viewer-link takes a read key: READ_PATHS
    app.include_router(admin.router)
    app.include_router(site_files.router)
    app.include_router(health.router)
    app.include_router(pages.router)

    app.add_middleware(UnhandledErrorMiddleware)  # innermost: errors become responses, keep-alive holds
    app.add_middleware(BodyLimitMiddleware, max_body=settings.max_body_bytes, max_upload=settings.max_upload_bytes)
    app.add_middleware(DrainMiddleware)  # after SIGTERM: 503 SHUTTING_DOWN for new requests
    install_access(app, settings)  # the query rate limiter; CORS (LAMP_CORS_ORIGINS) outside the body limit
    app.add_middleware(RequestIdMiddleware)
    app.add_middleware(HttpMetricsMiddleware)  # outermost: every answer counted, the middlewares' own too

    _install_openapi(app)
    return app


def _install_openapi(app: FastAPI) -> None:
    """OpenAPI whose query examples name the served demo site (regenerated when it changes)."""
    from .api.routes.common import BODY_SCHEMAS
    from .api.routes.query import query_examples

    cache: dict[str, Any] = {}

    def openapi() -> dict[str, Any]:
        services = getattr(app.state, "services", None)
        example = services.demo_example if services is not None else None
        key = repr(example)
        if cache.get("key") == key:
            return cache["schema"]
        schema = get_openapi(title=app.title, version=app.version, description=app.description,
                             routes=app.routes, tags=app.openapi_tags)
        _problem_responses_only(schema)
        _read_key_security(schema)
        schema.setdefault("components", {}).setdefault("schemas", {}).update(BODY_SCHEMAS)
        examples = query_examples(example)
        for path in ("/v1/query", "/query"):
            op = schema.get("paths", {}).get(path, {}).get("post")
            if op and "requestBody" in op:
                op["requestBody"]["content"]["application/json"]["examples"] = examples
        answer = _example_answer(services, example)
        for path in ("/v1/query", "/query"):
            op = schema.get("paths", {}).get(path, {}).get("post")
            if op and answer is not None:
                op["responses"]["200"]["content"]["application/json"]["example"] = answer
        if answer is not None or example is None:
            cache.update(key=key, schema=schema)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


READ_PATHS = ("/v1/query", "/query", "/v1/sites", "/metrics", "/v1/viewer-link")
"""Paths (and those below them) that take a read key when ``LAMP_READ_KEYS`` is set."""


def _read_key_security(schema: dict[str, Any]) -> None:
    """Document the optional read key: ``security: [{}, {ReadKey: []}]`` (none, or a Bearer read key)."""
    schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
    schemes["ReadKey"] = {"type": "http", "scheme": "bearer",
                          "description": "A read key from LAMP_READ_KEYS (or an admin key); needed only when "
                                         "the service sets LAMP_READ_KEYS (off by default)."}
    for path, ops in schema.get("paths", {}).items():
        if any(path == p or path.startswith(p + "/") for p in READ_PATHS):
            for op in ops.values():
                op["security"] = [{}, {"ReadKey": []}]


def _operation_id(route: APIRoute) -> str:
    """Readable operationIds for generated clients: the route function's name."""
    return route.name


def _example_answer(services, example: dict[str, Any] | None) -> dict[str, Any] | None:
    """The demo site's real answer to the documented example query (None until it is served)."""
    if services is None or not example or not services.readiness.ready:
        return None
    from .schemas import QueryRequest

    try:
        return services.engine.query(QueryRequest.model_validate(example))
    except Exception as e:  # noqa: BLE001 - the docs still load without a response example
        log.warning("no response example for /docs: %s", e)
        return None


def _problem_responses_only(schema: dict[str, Any]) -> None:
    """Errors are RFC 9457 problems: drop FastAPI's default 422 ``HTTPValidationError`` (schema
    violations are 400 problems here) and the plain-JSON twin of each problem response."""
    from .api.routes.common import problems

    bad_request = problems(400)[400]
    for ops in schema.get("paths", {}).values():
        for op in ops.values():
            responses = op.get("responses", {})
            for status, resp in list(responses.items()):
                content = resp.get("content", {})
                if "HTTPValidationError" in json.dumps(content):
                    del responses[status]
                    responses.setdefault("400", {"description": bad_request["description"],
                                                 "content": bad_request["content"]})
                elif "application/problem+json" in content:
                    content.pop("application/json", None)
    for name in ("HTTPValidationError", "ValidationError"):
        if f"#/components/schemas/{name}" not in json.dumps(schema.get("paths", {})):
            schema.get("components", {}).get("schemas", {}).pop(name, None)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("lamp")
    except Exception:  # noqa: BLE001 - not installed (source checkout)
        import lamp_core

        return getattr(lamp_core, "__version__", "0")
