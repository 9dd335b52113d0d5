"""Logging of the service: the request id of each HTTP request and the process's log setup.

- :class:`RequestIdMiddleware` takes ``X-Request-ID`` (or the trace id of ``traceparent``),
  else makes one, echoes it in the response and holds it in :data:`request_id_var` while the
  request runs;
- :class:`RequestIdFilter` puts that id into every log record (``%(request_id)s``);
- the same middleware writes the **access log**: one line per request on ``lamp.access`` at
  info (health checks and ``/metrics`` at debug) with method, path (no query string, never a
  body), status, duration and what :func:`annotate` added (``site``, ``level_name``,
  ``client_id`` of a query);
- :func:`configure_logging` is the root logging of a service process (``lamp serve``, each
  worker of ``--workers N``) in ``LAMP_LOG_FORMAT`` ``text`` or ``json`` (one JSON object a
  line, python-json-logger); uvicorn's own loggers propagate to it, so they share the format;
  :func:`set_levels` the levels of the service's own loggers, which ``create_app`` sets
  whoever runs it.
"""

from __future__ import annotations

import contextvars
import logging
import re
import time
import uuid
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: `lamp --help` loads app.cli, which imports this module
    from starlette.types import ASGIApp, Message, Receive, Scope, Send

    from .settings import Settings

request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("lamp_request_id", default="-")
_context_var: contextvars.ContextVar[dict | None] = contextvars.ContextVar("lamp_log_context", default=None)
access_log = logging.getLogger("lamp.access")
LOG_FORMATS = ("text", "json")
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s"
_QUIET_PATHS = ("/livez", "/readyz", "/healthz", "/metrics")
"""Polled by load balancers and Prometheus: their access lines are at debug."""


def annotate(**fields) -> None:
    """Add fields (e.g. ``site``, ``level_name``, ``client_id``) to the current request's log
    records and access line; None values are skipped; a no-op outside a request."""
    ctx = _context_var.get()
    if ctx is not None:
        ctx.update({k: v for k, v in fields.items() if v is not None})
_RID_RE = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_TRACEPARENT_RE = re.compile(r"^[0-9a-f]{2}-([0-9a-f]{32})-[0-9a-f]{16}-[0-9a-f]{2}$")


class RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
        for k, v in (_context_var.get() or {}).items():
            if not hasattr(record, k):
                setattr(record, k, v)
        return True


class RequestIdMiddleware:
    """Accept ``X-Request-ID`` (or the trace id of ``traceparent``), else make one; echo it in
    the response and in log records."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "").strip()
        if not _RID_RE.match(rid):
            m = _TRACEPARENT_RE.match(headers.get("traceparent", "").strip())
            rid = m.group(1) if m else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        token = request_id_var.set(rid)
        ctx_token = _context_var.set({})
        t0 = time.perf_counter()
        status = [500]

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message.get("status", 500))
                hdrs = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"]
                hdrs.append((b"x-request-id", rid.encode("latin-1")))
                message = {**message, "headers": hdrs}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            path = scope.get("path", "")
            ms = round((time.perf_counter() - t0) * 1e3, 2)
            level = logging.DEBUG if path in _QUIET_PATHS else logging.INFO
            if access_log.isEnabledFor(level):
                extra = {k: v for k, v in (_context_var.get() or {}).items() if k != "status"}
                more = "".join(f" {k}={v}" for k, v in extra.items())
                access_log.log(level, "%s %s %d %.1f ms%s", scope.get("method", "-"), path, status[0], ms, more,
                               extra={"method": scope.get("method"), "path": path, "status": status[0],
                                      "duration_ms": ms, "client": (scope.get("client") or ("-",))[0], **extra})
            _context_var.reset(ctx_token)
            request_id_var.reset(token)


def set_levels(level: str) -> None:
    """Levels of the service's loggers; handlers (and RequestIdFilter) are the runner's business
    (``lamp serve`` installs them with :func:`configure_logging`)."""
    for name in ("lamp", "lamp_core"):
        logging.getLogger(name).setLevel(level.upper())


def make_formatter(fmt: str) -> logging.Formatter:
    """``text``: ``time LEVEL logger [request id]: message``; ``json``: one object a line with
    ``time``, ``level``, ``logger``, ``request_id``, ``message`` and every extra field of the
    record (the access line's ``method``, ``path``, ``status``, ``duration_ms``, ``site`` ...)."""
    if fmt == "text":
        return logging.Formatter(TEXT_FORMAT)
    try:
        from pythonjsonlogger.json import JsonFormatter
    except ImportError:  # python-json-logger < 3
        from pythonjsonlogger.jsonlogger import JsonFormatter
    return JsonFormatter("%(asctime)s %(levelname)s %(name)s %(request_id)s %(message)s",
                         rename_fields={"asctime": "time", "levelname": "level", "name": "logger"},
                         json_ensure_ascii=False)


def configure_logging(settings: Settings) -> None:
    """Root logging of a service process: level, ``LAMP_LOG_FORMAT`` and the request id in every
    record. uvicorn runs with ``log_config=None`` (``app.cli``), so its loggers reach this handler."""
    handler = logging.StreamHandler()
    handler.setFormatter(make_formatter(settings.log_format))
    handler.addFilter(RequestIdFilter())
    logging.basicConfig(level=settings.log_level.upper(), handlers=[handler])
    if settings.log_level != "debug":
        logging.getLogger("alembic").setLevel(logging.WARNING)
