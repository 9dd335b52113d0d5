"""Logging of the service: the request id of each HTTP request and the process's log setup.

- :class:`RequestIdMiddleware` takes ``X-Request-ID`` (or the trace id of ``traceparent``),
  else makes one, echoes it in the response and holds it in :data:`request_id_var` while the
  request runs;
- :class:`RequestIdFilter` puts that id into every log record (``%(request_id)s``);
- :func:`configure_logging` is the root logging of a service process (``lamp serve``, each
  worker of ``--workers N``); :func:`set_levels` the levels of the service's own loggers,
  which ``create_app`` sets whoever runs it.
"""

from __future__ import annotations

import contextvars
import logging
import re
import uuid
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: `lamp --help` loads app.cli, which imports this module
    from starlette.types import ASGIApp, Message, Receive, Scope, Send

    from .settings import Settings

request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("lamp_request_id", default="-")
_RID_RE = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_TRACEPARENT_RE = re.compile(r"^[0-9a-f]{2}-([0-9a-f]{32})-[0-9a-f]{16}-[0-9a-f]{2}$")


class RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id_var.get()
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

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                hdrs = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"]
                hdrs.append((b"x-request-id", rid.encode("latin-1")))
                message = {**message, "headers": hdrs}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            request_id_var.reset(token)


def set_levels(level: str) -> None:
    """Levels of the service's loggers; handlers (and RequestIdFilter) are the runner's business
    (``lamp serve`` installs them with :func:`configure_logging`)."""
    for name in ("lamp", "lamp_core"):
        logging.getLogger(name).setLevel(level.upper())


def configure_logging(settings: Settings) -> None:
    """Root logging of a service process: level and the request id in every record."""
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s")
    for h in logging.getLogger().handlers:
        h.addFilter(RequestIdFilter())
    if settings.log_level != "debug":
        logging.getLogger("alembic").setLevel(logging.WARNING)
