"""RFC 9457 problem details for everything a client can cause.

Every error response is ``application/problem+json``::

    {"type": "/problems/unknown-site", "title": "Unknown site", "status": 404,
     "detail": "no site 'x'; known: campus", "instance": "/v1/query", "code": "UNKNOWN_SITE",
     "errors": [{"pointer": "/site_id", "detail": "..."}], "request_id": "..."}

``code`` is stable (clients branch on it); ``type`` resolves to ``/problems/<slug>`` on the
service, which describes the code. Domain errors of ``lamp_core`` (``LampError.code``) are
mapped to HTTP in one handler (:func:`lamp_error_handler`).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import JSONResponse

from lamp_core.errors import LampError

log = logging.getLogger("lamp.errors")

PROBLEM_JSON = "application/problem+json"


@dataclass(frozen=True)
class ProblemType:
    code: str
    status: int
    title: str
    description: str

    @property
    def slug(self) -> str:
        return self.code.lower().replace("_", "-")

    @property
    def type_uri(self) -> str:
        return f"/problems/{self.slug}"


_TYPES = [
    ProblemType("BAD_REQUEST", 400, "Bad request",
                "The body is not valid JSON or does not match the schema; `errors` lists each "
                "offending member as a JSON pointer."),
    ProblemType("UNAUTHORIZED", 401, "Authentication required",
                "Admin endpoints, and the reads when `LAMP_READ_KEYS` is set (queries, heatmaps, site listings, "
                "`/metrics`), need `Authorization: Bearer <key>` (RFC 6750)."),
    ProblemType("FORBIDDEN", 403, "Forbidden",
                "The Bearer key is not one of the configured keys (`LAMP_ADMIN_KEYS` for admin endpoints; "
                "`LAMP_READ_KEYS` or an admin key for the reads)."),
    ProblemType("CORS_REJECTED", 400, "CORS preflight rejected",
                "A browser's preflight named an origin, method or header the service does not allow "
                "(`LAMP_CORS_ORIGINS`)."),
    ProblemType("NOT_FOUND", 404, "Not found", "No such resource."),
    ProblemType("UNKNOWN_SITE", 404, "Unknown site", "No site with this `site_id` is loaded."),
    ProblemType("UNKNOWN_MAP", 404, "Unknown map", "No map is imported for this site and level."),
    ProblemType("METHOD_NOT_ALLOWED", 405, "Method not allowed", "The resource does not support this method."),
    ProblemType("MAP_EXISTS", 409, "Map exists",
                "A map for this site and level is already imported; replace it with PUT."),
    ProblemType("MAP_CHANGED", 409, "Map changed",
                "The level got a new version while an update of it ran (another replica imported or updated "
                "it); the update was not applied: send it again."),
    ProblemType("PAYLOAD_TOO_LARGE", 413, "Payload too large",
                "The request body exceeds `LAMP_MAX_BODY_BYTES` (or `LAMP_MAX_UPLOAD_BYTES` for uploads)."),
    ProblemType("UNSUPPORTED_MEDIA_TYPE", 415, "Unsupported media type",
                "Send `application/json`, `multipart/form-data` or a `.tar.gz` / `.zip` archive."),
    ProblemType("RATE_LIMITED", 429, "Too many queries",
                "This client sent more queries than `LAMP_QUERY_RATE_LIMIT` allows (a client is its read key, "
                "else its `client_id`, else its address); retry after `Retry-After` seconds."),
    ProblemType("UNKNOWN_LEVEL", 422, "Unknown level", "The site has no level of this `level_name`."),
    ProblemType("BAD_POSE", 422, "Bad pose",
                "A pose is malformed, has non-finite numbers or a zero quaternion, or is not in the "
                "`map` frame."),
    ProblemType("START_OFF_MAP", 422, "Start off the map",
                "The start is farther than `options.max_start_distance_m` (default "
                "`LAMP_MAX_START_DISTANCE_M`, 25 m) from every graph node of its level: check the frame "
                "and the level."),
    ProblemType("BAD_GOAL", 422, "Bad goal",
                "The goal needs exactly one of `text`, `embedding` or `image`, with finite values."),
    ProblemType("EMPTY_TEXT", 422, "Empty goal text", "`goal.text` is empty or only whitespace."),
    ProblemType("TEXT_TOO_LONG", 422, "Goal text too long", "`goal.text` exceeds `LAMP_MAX_TEXT_LENGTH`."),
    ProblemType("WRONG_DIMENSION", 422, "Wrong embedding dimension",
                "`goal.embedding` must have the dimension of the map's encoder."),
    ProblemType("GOAL_NOT_SUPPORTED", 422, "Goal kind not supported",
                "This map's encoder cannot embed this kind of goal (e.g. images on a text-only encoder)."),
    ProblemType("BAD_OPTIONS", 422, "Bad options", "A query option is out of range."),
    ProblemType("NO_VALID_ROUTE", 422, "No valid route",
                "The graph has no traversable route from the start to the goal."),
    ProblemType("BAD_BUNDLE", 422, "Bad map bundle",
                "The bundle is malformed, fails its sha256 check, or does not match the target map."),
    ProblemType("BAD_SITE", 422, "Bad site file",
                "The site file (lamp-site/1) is malformed or does not fit the site's maps: the message names "
                "the file, the entry and the field (unknown level, lift door off the map, duplicate id)."),
    ProblemType("ENCODER_MISMATCH", 422, "Encoder mismatch",
                "The levels of a site must share one encoder (and dimension) for one query to search them all."),
    ProblemType("UPDATE_ENCODER_MISMATCH", 422, "Update from another encoder",
                "The new capture was embedded by another encoder (or dimension) than the map; the current "
                "version keeps serving."),
    ProblemType("UPDATE_FRAME_MISMATCH", 422, "Update in another frame",
                "The new capture's poses are in another frame than the map's; align the drive to the map's "
                "frame first. The current version keeps serving."),
    ProblemType("UPDATE_LEVEL_MISMATCH", 422, "Update of another level",
                "The new capture is of another site or level than the map it was sent to; the current "
                "version keeps serving."),
    ProblemType("UPDATE_DRIVE_DISJOINT", 422, "Drive never meets the map",
                "No pose of the new drive comes within the join radius of the map's graph (or every meeting "
                "crosses an occupied cell of its floor plan): the drive cannot be joined to the map. The "
                "current version keeps serving."),
    ProblemType("BAD_FLOORPLAN", 422, "Bad floor plan",
                "The Nav2 map (map.yaml + PGM/PNG image) cannot be read: a key is missing or invalid, "
                "or the image is unreadable or too large."),
    ProblemType("BAD_ARCHIVE", 422, "Bad archive",
                "The upload is not a safe tar.gz/zip archive holding one bundle (no links, no paths "
                "outside the archive)."),
    ProblemType("PATH_NOT_ALLOWED", 422, "Path not allowed",
                "Server-side imports must name a directory inside `LAMP_DATA_DIR`."),
    ProblemType("RANDOM_WEIGHTS_REFUSED", 422, "Random weights refused",
                "The bundle was built with test-only random encoder weights; set "
                "`LAMP_ALLOW_RANDOM_WEIGHTS=1` to accept it (never in production)."),
    ProblemType("ENCODER_UNAVAILABLE", 503, "Encoder unavailable",
                "The map's encoder cannot be loaded on this server (weights missing)."),
    ProblemType("MAP_UNAVAILABLE", 503, "Map unavailable",
                "The level is imported but its bundle failed to load; an admin must re-import it."),
    ProblemType("MAP_LOADING", 503, "Map loading",
                "The level was evicted from memory under `LAMP_MAP_MEMORY_MB` and its load takes longer than "
                "`LAMP_MAP_LOAD_WAIT_S`; it goes on: retry after `Retry-After` seconds."),
    ProblemType("NOT_READY", 503, "Not ready", "Maps are still loading; retry after `Retry-After` seconds."),
    ProblemType("HEATMAP_BUSY", 503, "Heatmaps busy",
                "As many heatmaps as `LAMP_HEATMAP_CONCURRENCY` allows are being computed; retry after "
                "`Retry-After` seconds."),
    ProblemType("DATABASE_UNAVAILABLE", 503, "Database unavailable",
                "The database cannot be reached (restarting, or the network to it is down). Queries on "
                "loaded maps keep answering from memory; imports, deletes, site files and listings need the "
                "database: retry after `Retry-After` seconds."),
    ProblemType("SHUTTING_DOWN", 503, "Shutting down",
                "The service is draining before it stops (SIGTERM): requests in flight finish, new ones are "
                "refused; retry after `Retry-After` seconds on another replica."),
    ProblemType("INSUFFICIENT_STORAGE", 507, "Insufficient storage",
                "The disk holding `LAMP_DATA_DIR` (or the database) is full; the import was rolled back and "
                "the previous version keeps serving. Free space, then retry."),
    ProblemType("INTERNAL", 500, "Internal error",
                "An unexpected error; the response carries the request id to find it in the logs."),
]
PROBLEM_TYPES: dict[str, ProblemType] = {t.code: t for t in _TYPES}
_BY_SLUG = {t.slug: t for t in _TYPES}

# lamp_core domain codes that are not listed above map to these statuses.
_LAMP_STATUS = {"BAD_CONFIG": 422, "BAD_CAPTURE": 422, "BAD_QUERY": 422, "LAMP_ERROR": 422,
                "BAD_ALIGNMENT": 422}


def problem_by_slug(slug: str) -> ProblemType | None:
    return _BY_SLUG.get(slug)


class ApiError(StarletteHTTPException):
    """An error a client caused, rendered as problem+json with a stable ``code``.

    Subclasses Starlette's HTTPException so that framework code which re-raises HTTP
    exceptions (e.g. body parsing) passes it through unchanged.
    """

    def __init__(self, code: str, detail: str, *, status: int | None = None,
                 errors: list[dict[str, str]] | None = None, headers: dict[str, str] | None = None,
                 title: str | None = None):
        pt = PROBLEM_TYPES.get(code)
        status = status or (pt.status if pt else 400)
        super().__init__(status_code=status, detail=detail, headers=headers)
        self.code = code
        self.title = title or (pt.title if pt else code.replace("_", " ").capitalize())
        self.errors = errors or []


def not_ready(detail: str = "maps are still loading; retry shortly", retry_after: int = 5) -> ApiError:
    """503 ``NOT_READY`` with ``Retry-After``: the one place that says maps are still loading."""
    return ApiError("NOT_READY", detail, headers={"Retry-After": str(retry_after)})


DATABASE_RETRY_AFTER_S = 5
"""``Retry-After`` of a ``DATABASE_UNAVAILABLE`` answer (a restart of PostgreSQL takes seconds)."""


def database_unavailable() -> ApiError:
    """503 ``DATABASE_UNAVAILABLE`` with ``Retry-After`` for a lost database connection (the
    driver's message, which names hosts, goes to the log, not to the client)."""
    return ApiError("DATABASE_UNAVAILABLE", f"the database cannot be reached; retry in {DATABASE_RETRY_AFTER_S} s "
                                            f"(queries on loaded maps keep answering)",
                    headers={"Retry-After": str(DATABASE_RETRY_AFTER_S)})


def is_database_outage(exc: BaseException) -> bool:
    """True for SQLAlchemy errors that mean the database cannot be reached (connection refused or
    cut, pool exhausted while it is away) rather than a bug in a statement."""
    from sqlalchemy import exc as sa

    if isinstance(exc, (sa.OperationalError, sa.InterfaceError, sa.DisconnectionError, sa.TimeoutError)):
        return True
    return isinstance(exc, sa.DBAPIError) and bool(exc.connection_invalidated)


def _causes(exc: BaseException):
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def is_disk_full(exc: BaseException) -> bool:
    """True when ``exc`` (or what caused it) is a full disk: ``ENOSPC`` / ``EDQUOT``, or SQLite's
    "database or disk is full"."""
    import errno

    for e in _causes(exc):
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if type(e).__name__ == "OperationalError" and "database or disk is full" in str(e):
            return True
    return False


def disk_full(data_dir) -> ApiError:
    """507 ``INSUFFICIENT_STORAGE`` naming the data directory and its free space."""
    import shutil

    try:
        usage = shutil.disk_usage(data_dir)
        space = f": {usage.free / 2**20:.1f} MiB free of {usage.total / 2**20:.1f} MiB"
    except OSError:
        space = ""
    return ApiError("INSUFFICIENT_STORAGE", f"no space left on the disk holding LAMP_DATA_DIR ({data_dir}){space}; "
                                            f"the import was rolled back and the previous version keeps serving: "
                                            f"free space, then retry")


def api_error_from_lamp(e: LampError) -> ApiError:
    """Translate a ``lamp_core`` domain error (its ``code`` and ``pointer``) into an ApiError."""
    code = getattr(e, "code", "LAMP_ERROR") or "LAMP_ERROR"
    pt = PROBLEM_TYPES.get(code)
    status = pt.status if pt else _LAMP_STATUS.get(code, 422)
    pointer = getattr(e, "pointer", None)
    errors = []
    if pointer:
        errors.append({"pointer": pointer if pointer.startswith("/") else "/" + pointer.replace(".", "/"),
                       "detail": str(e)})
    headers = {"Retry-After": str(getattr(e, "retry_after", 30))} if status == 503 else None
    return ApiError(code, str(e), status=status, errors=errors, headers=headers)


def _finite(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def problem_body(request: Request | None, *, code: str, status: int, detail: str, title: str | None = None,
                 errors: list[dict[str, str]] | None = None) -> dict[str, Any]:
    pt = PROBLEM_TYPES.get(code)
    body: dict[str, Any] = {
        "type": pt.type_uri if pt else "about:blank",
        "title": title or (pt.title if pt else "Error"),
        "status": status,
        "detail": detail,
        "instance": request.url.path if request is not None else None,
        "code": code,
    }
    if errors:
        body["errors"] = errors
    rid = getattr(request.state, "request_id", None) if request is not None else None
    if rid:
        body["request_id"] = rid
    return _finite(body)


def problem_response(request: Request | None, *, code: str, status: int, detail: str,
                     title: str | None = None, errors: list[dict[str, str]] | None = None,
                     headers: dict[str, str] | None = None) -> JSONResponse:
    body = problem_body(request, code=code, status=status, detail=detail, title=title, errors=errors)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


async def send_problem(scope, send, status: int, code: str, detail: str,
                       headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    """A problem+json answer straight from an ASGI middleware (before routing: the body limit,
    the drain), closing the connection."""
    body = problem_body(None, code=code, status=status, detail=detail)
    body["instance"] = scope.get("path")
    rid = (scope.get("state") or {}).get("request_id")
    if rid:
        body["request_id"] = rid
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(data)).encode()),
                            (b"connection", b"close"), *headers]})
    await send({"type": "http.response.body", "body": data})


# ---------------------------------------------------------------------- handlers
async def api_error_handler(request: Request, exc: ApiError) -> JSONResponse:
    return problem_response(request, code=exc.code, status=exc.status_code, detail=str(exc.detail),
                            title=exc.title, errors=exc.errors, headers=exc.headers)


async def lamp_error_handler(request: Request, exc: LampError) -> JSONResponse:
    """The one place where ``lamp_core`` domain errors become HTTP responses."""
    return await api_error_handler(request, api_error_from_lamp(exc))


def allowed_methods(request: Request) -> list[str]:
    """Every method some route serves at the request's path (a 405's ``Allow``, RFC 9110 15.5.6):
    Starlette names only the methods of the first route whose path matched."""
    from starlette.routing import Match

    router = getattr(request.app, "router", None)
    methods = []
    for method in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"):
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] == Match.FULL for route in getattr(router, "routes", [])):
            methods.append(method)
    return methods


async def http_exception_handler(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    headers = dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 405 and (allow := allowed_methods(request)):
        headers["Allow"] = ", ".join(allow)
    code = {400: "BAD_REQUEST", 401: "UNAUTHORIZED", 403: "FORBIDDEN", 404: "NOT_FOUND",
            405: "METHOD_NOT_ALLOWED", 413: "PAYLOAD_TOO_LARGE", 415: "UNSUPPORTED_MEDIA_TYPE",
            503: "NOT_READY"}.get(exc.status_code, "BAD_REQUEST" if exc.status_code < 500 else "INTERNAL")
    detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
    return problem_response(request, code=code, status=exc.status_code, detail=detail, headers=headers or None)


def pointer_from_loc(loc: tuple | list) -> str:
    """Pydantic error location -> JSON pointer (``("body", "start", "pose")`` -> ``/start/pose``)."""
    parts = list(loc)
    if parts and parts[0] in ("body", "query", "path", "header", "cookie"):
        kind = parts.pop(0)
        if kind != "body":
            parts = [kind] + parts  # e.g. /query/top_k for query parameters
    out = []
    for p in parts:
        s = str(p).replace("~", "~0").replace("/", "~1")
        out.append(s)
    return "/" + "/".join(out) if out else ""


def validation_errors(exc_errors: list[dict[str, Any]]) -> list[dict[str, str]]:
    out = []
    for err in exc_errors:
        loc = err.get("loc", ())
        out.append({"pointer": pointer_from_loc(loc), "detail": err.get("msg", "invalid")})
    return out


async def validation_error_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    raw = list(exc.errors())
    if any(e.get("type") == "json_invalid" for e in raw):
        err = next(e for e in raw if e.get("type") == "json_invalid")
        ctx = err.get("ctx") or {}
        return problem_response(request, code="BAD_REQUEST", status=400,
                                detail=f"malformed JSON body: {ctx.get('error', err.get('msg'))}",
                                errors=[{"pointer": "", "detail": "not valid JSON"}])
    errors = validation_errors(raw)
    codes = {e.get("type") for e in raw}
    if len(codes) == 1 and (pt := PROBLEM_TYPES.get(codes.pop() or "")) is not None:
        # A model's own check (PydanticCustomError typed with a problem code, e.g. BAD_GOAL).
        return problem_response(request, code=pt.code, status=pt.status, detail="; ".join(
            f"{e['pointer'] or '/'}: {e['detail']}" for e in errors), errors=errors)
    # One rule for missing members: a required member that is absent (``start`` as much as
    # ``goal``) is a schema violation, 400; a start that is present but malformed is BAD_POSE.
    start_missing = any(e.get("type") == "missing" and tuple(e.get("loc", ())) == ("body", "start") for e in raw)
    if errors and not start_missing and all(e["pointer"].startswith("/start") for e in errors):
        # A start pose of the wrong shape is a BAD_POSE, whatever pydantic calls it.
        return problem_response(request, code="BAD_POSE", status=422,
                                detail="malformed start pose: " + "; ".join(
                                    f"{e['pointer']}: {e['detail']}" for e in errors), errors=errors)
    detail = "; ".join(f"{e['pointer'] or '/'}: {e['detail']}" for e in errors[:5])
    if len(errors) > 5:
        detail += f"; and {len(errors) - 5} more"
    return problem_response(request, code="BAD_REQUEST", status=400, detail=f"invalid request: {detail}",
                            errors=errors)


class UnhandledErrorMiddleware:
    """Turns any exception that escapes a route into a handled ``500`` problem response.

    Starlette's own last-resort handler (``ServerErrorMiddleware``) sends the 500 and then
    re-raises, and the server closes the connection after it without ``Connection: close``, so a
    pooling client's next request on that connection is reset. Here the exception ends with the
    response: the connection stays usable. An exception after the response started (nothing
    can be sent any more) is logged and the connection closed by the server, as it must be.
    """

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_tracked(message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_tracked)
        except Exception as exc:  # noqa: BLE001 - the last resort: every error becomes a response
            request = Request(scope)
            if started:
                log.error("error after the response started on %s %s (request %s)", request.method,
                          request.url.path, (scope.get("state") or {}).get("request_id"), exc_info=exc)
                raise
            response = await unhandled_error_handler(request, exc)
            await response(scope, receive, send)


async def unhandled_error_handler(request: Request, exc: Exception) -> JSONResponse:
    rid = getattr(request.state, "request_id", None)
    if is_disk_full(exc):  # checked first: SQLite's "disk is full" is an OperationalError too
        services = getattr(request.app.state, "services", None)
        data_dir = services.settings.resolved_data_dir if services is not None else "?"
        log.error("disk full on %s %s (request %s): %s: %s", request.method, request.url.path, rid,
                  type(exc).__name__, exc)
        return await api_error_handler(request, disk_full(data_dir))
    if is_database_outage(exc):  # an operational state, not a bug: 503 with Retry-After, no traceback
        log.warning("database unavailable on %s %s (request %s): %s: %s", request.method, request.url.path, rid,
                    type(exc).__name__, str(exc).splitlines()[0][:200] if str(exc) else "")
        return await api_error_handler(request, database_unavailable())
    log.error("unhandled error on %s %s (request %s)", request.method, request.url.path, rid, exc_info=exc)
    metrics = getattr(getattr(request.app.state, "services", None), "metrics", None)
    if metrics is not None:
        metrics.unhandled_errors.inc()
    return problem_response(request, code="INTERNAL", status=500,
                            detail=f"unexpected server error; quote request id {rid} when reporting it")


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, api_error_handler)
    app.add_exception_handler(LampError, lamp_error_handler)
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(StarletteHTTPException, http_exception_handler)
    app.add_exception_handler(Exception, unhandled_error_handler)
