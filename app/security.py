"""Who may read, how often, and from which web origins.

- **Read keys** (``LAMP_READ_KEYS``, off by default): with keys configured, queries, heatmaps,
  site listings and ``/metrics`` need ``Authorization: Bearer <key>`` (a read key or an admin
  key): 401 ``UNAUTHORIZED`` with ``WWW-Authenticate`` without one, 403 ``FORBIDDEN`` for a
  wrong one. Health checks, the landing page, ``/docs`` and ``/problems`` stay open.
- **Query rate limit** (``LAMP_QUERY_RATE_LIMIT``, off by default): per client on ``POST
  /v1/query`` (and ``/query``), in the ``limits`` library's notation (``20/second``,
  ``10/second;300/minute``), a moving window in this process's memory. The client is its read
  key when it sent one, else the query's ``client_id``, else its address; over the limit:
  429 ``RATE_LIMITED`` with ``Retry-After``.
- **CORS** (``LAMP_CORS_ORIGINS``, off by default): Starlette's ``CORSMiddleware`` for those
  origins; a refused preflight is a 400 ``CORS_REJECTED`` problem like every other error.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import threading
import time
from fastapi import Request
from starlette.middleware.cors import CORSMiddleware
from starlette.responses import Response

from .errors import ApiError, problem_response
from .settings import Settings, parse_rate_limit

READ_CHALLENGE = 'Bearer realm="lamp"'
CORS_ALLOW_HEADERS = ("Authorization", "Content-Type", "X-Request-ID", "traceparent", "X-Filename")
CORS_EXPOSE_HEADERS = ("X-Request-ID", "Retry-After", "X-Heatmap-Extent", "X-Heatmap-Range",
                       "X-Heatmap-Resolution")


def bearer_token(request: Request, challenge: str) -> str:
    """The Bearer credential of the request; 401 ``UNAUTHORIZED`` (with ``WWW-Authenticate``)
    when there is none or the scheme is not Bearer."""
    header = request.headers.get("authorization", "")
    scheme, _, token = header.strip().partition(" ")
    if not header:
        raise ApiError("UNAUTHORIZED", "this endpoint needs 'Authorization: Bearer <key>'",
                       headers={"WWW-Authenticate": challenge})
    if scheme.lower() != "bearer" or not token.strip():
        raise ApiError("UNAUTHORIZED", "the Authorization header must use the Bearer scheme",
                       headers={"WWW-Authenticate": challenge + ', error="invalid_request"'})
    return token.strip()


def key_matches(given: str, keys: list[str]) -> bool:
    """Constant-time comparison against every key."""
    ok = False
    for key in keys:
        ok |= hmac.compare_digest(given.encode(), key.encode())
    return ok


def require_read(request: Request) -> None:
    """The route dependency of the reads: nothing to check when no read keys are configured."""
    settings: Settings = request.app.state.settings
    keys = settings.read_key_list
    if not keys:
        return
    token = bearer_token(request, READ_CHALLENGE)
    if not key_matches(token, keys + settings.admin_key_list):
        raise ApiError("FORBIDDEN", "the Bearer key is not a read key (LAMP_READ_KEYS) or an admin key")
    request.state.read_key = token


# ---------------------------------------------------------------------- rate limit
def client_identity(request: Request, client_id: str | None) -> str:
    """Who a query counts against: its read key (a digest of it), else its ``client_id``, else
    its address."""
    key = getattr(request.state, "read_key", None)
    if key:
        return "key:" + hashlib.sha256(key.encode()).hexdigest()[:16]
    if client_id:
        return "client:" + client_id
    return "addr:" + (request.client.host if request.client else "-")


class QueryRateLimiter:
    """A moving-window limit per client (``limits``, in memory: per process)."""

    def __init__(self, spec: str) -> None:
        from limits import storage, strategies

        self.spec = spec
        self.items = parse_rate_limit(spec)
        self.limiter = strategies.MovingWindowRateLimiter(storage.MemoryStorage())
        self._lock = threading.Lock()

    def check(self, identity: str) -> None:
        """Count one query of ``identity``; 429 ``RATE_LIMITED`` with ``Retry-After`` (whole
        seconds until the window lets the next one in) when any item is used up."""
        with self._lock:  # test-then-hit as one step: a refused query consumes nothing
            full = [item for item in self.items if not self.limiter.test(item, "query", identity)]
            if not full:
                for item in self.items:
                    self.limiter.hit(item, "query", identity)
                return
            reset = max(self.limiter.get_window_stats(item, "query", identity).reset_time for item in full)
        retry = max(1, math.ceil(reset - time.time()))
        raise ApiError("RATE_LIMITED", f"more than {full[0]} queries from this client "
                                       f"({identity.split(':', 1)[0]}); retry in {retry} s",
                       headers={"Retry-After": str(retry)})


def limit_query(request: Request, client_id: str | None) -> None:
    """Apply ``LAMP_QUERY_RATE_LIMIT`` to a query (no-op when it is not set)."""
    limiter = getattr(request.app.state, "query_limiter", None)
    if limiter is None:
        return
    try:
        limiter.check(client_identity(request, client_id))
    except ApiError:
        services = getattr(request.app.state, "services", None)
        if services is not None:
            services.metrics.rate_limited.inc()
            services.metrics.outcome("RATE_LIMITED")
        raise


# ---------------------------------------------------------------------- CORS
class ProblemCORSMiddleware(CORSMiddleware):
    """Starlette's CORS, with a refused preflight as a problem+json ``CORS_REJECTED``."""

    def preflight_response(self, request_headers) -> Response:
        response = super().preflight_response(request_headers)
        if response.status_code != 400:
            return response
        detail = response.body.decode(errors="replace")
        problem = problem_response(None, code="CORS_REJECTED", status=400,
                                   detail=f"{detail} (allowed origins: LAMP_CORS_ORIGINS)")
        for k in ("access-control-allow-origin", "vary"):
            if k in response.headers:
                problem.headers[k] = response.headers[k]
        return problem


def install_access(app, settings: Settings) -> None:
    """The query rate limiter and the CORS middleware, as the settings ask."""
    app.state.query_limiter = QueryRateLimiter(settings.query_rate_limit) if settings.query_rate_limit else None
    origins = settings.cors_origin_list
    if origins:
        app.add_middleware(ProblemCORSMiddleware, allow_origins=origins, allow_methods=["GET", "POST", "PUT",
                                                                                         "DELETE", "OPTIONS"],
                           allow_headers=list(CORS_ALLOW_HEADERS), expose_headers=list(CORS_EXPOSE_HEADERS),
                           allow_credentials=False, max_age=600)


# ---------------------------------------------------------------------- the viewer
VIEWER_COOKIE = "lamp_viewer"
VIEWER_LINK_TTL_S = 8 * 3600
"""How long a viewer link (and the cookie it sets) is good for."""


def _viewer_secret(settings: Settings) -> bytes:
    """The signing secret of viewer links: derived from the read keys (changing the keys voids
    every link given out)."""
    return hashlib.sha256(b"lamp-viewer-link\n" + "\n".join(sorted(settings.read_key_list)).encode()).digest()


def viewer_token(settings: Settings, ttl_s: float = VIEWER_LINK_TTL_S, now: float | None = None) -> tuple[str, int]:
    """A signed token good until ``now + ttl_s``: ``<expiry>.<hmac-sha256>``; returns it and the expiry."""
    expires = int((time.time() if now is None else now) + ttl_s)
    sig = hmac.new(_viewer_secret(settings), f"v1:{expires}".encode(), hashlib.sha256).hexdigest()
    return f"{expires}.{sig}", expires


def viewer_token_ok(settings: Settings, token: str | None, now: float | None = None) -> bool:
    """True for a token of :func:`viewer_token` that has not expired (constant-time check)."""
    expires, _, sig = (token or "").partition(".")
    if not expires.isdigit() or not sig:
        return False
    want = hmac.new(_viewer_secret(settings), f"v1:{expires}".encode(), hashlib.sha256).hexdigest()
    return hmac.compare_digest(sig, want) and int(expires) > (time.time() if now is None else now)


def viewer_access(settings: Settings):
    """The viewer's ``ViewerConfig.access`` when read keys are set (None: the viewer is open): a
    websocket handshake is let in when it carries a valid ``lamp_viewer`` cookie (set by ``GET
    /viewer?token=``) or ``lamp_token`` in its query string."""
    if not settings.read_key_list:
        return None
    from http.cookies import SimpleCookie
    from urllib.parse import parse_qs, urlsplit

    def access(path: str, headers) -> bool:
        cookie_header = next((v for k, v in headers.items() if k.lower() == "cookie"), "")
        jar = SimpleCookie()
        try:
            jar.load(cookie_header)
        except Exception:  # noqa: BLE001 - a malformed cookie header admits nobody
            jar = SimpleCookie()
        tokens = [jar[VIEWER_COOKIE].value] if VIEWER_COOKIE in jar else []
        tokens += parse_qs(urlsplit(path).query).get("lamp_token", [])
        return any(viewer_token_ok(settings, t) for t in tokens)

    return access
