"""``LampClient``: the HTTP calls, with timeouts and retries on ``503`` + ``Retry-After``."""

from __future__ import annotations

import email.utils
import logging
import time
from collections.abc import Callable, Mapping
from typing import Any

import httpx

from .models import Answer, Site, problem_of

log = logging.getLogger("lamp_client")


class LampApiError(Exception):
    """An error answer of the service (RFC 9457 problem): ``status``, stable ``code``, ``detail``,
    ``errors`` (JSON pointers into the request) and the whole ``problem``."""

    def __init__(self, status: int, code: str, detail: str, problem: Mapping[str, Any] | None = None):
        super().__init__(f"{status} {code}: {detail}")
        self.status, self.code, self.detail = status, code, detail
        self.problem = dict(problem or {})
        self.errors = list(self.problem.get("errors") or [])


def retry_after_seconds(value: str | None, now: float | None = None) -> float | None:
    """``Retry-After`` (RFC 9110: delay seconds or an HTTP date) in seconds, or None."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


class LampClient:
    """A client of one LAMP service.

    ``timeout``: seconds per request (connect, read, write, pool). ``retries``: how many times a
    ``503`` (maps still loading, encoder busy) is retried, waiting what its ``Retry-After`` says
    (at most ``max_retry_wait`` s each; ``backoff`` s doubling when there is no header). Other
    errors raise :class:`LampApiError` at once. ``transport``/``headers`` go to ``httpx.Client``.
    """

    def __init__(self, base_url: str, *, timeout: float = 10.0, retries: int = 3, max_retry_wait: float = 30.0,
                 backoff: float = 0.5, headers: Mapping[str, str] | None = None,
                 transport: httpx.BaseTransport | None = None, sleep: Callable[[float], None] = time.sleep):
        if retries < 0 or timeout <= 0 or max_retry_wait < 0 or backoff < 0:
            raise ValueError(f"bad client settings: retries={retries}, timeout={timeout}, "
                             f"max_retry_wait={max_retry_wait}, backoff={backoff}")
        self.retries, self.max_retry_wait, self.backoff = retries, max_retry_wait, backoff
        self._sleep = sleep
        self._http = httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout, headers=dict(headers or {}),
                                  transport=transport)

    # ------------------------------------------------------------------ plumbing
    def __enter__(self) -> "LampClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, **kw) -> Any:
        """One call, retried on 503; returns the decoded JSON body or raises LampApiError."""
        for attempt in range(self.retries + 1):
            r = self._http.request(method, path, **kw)
            if r.status_code == 503 and attempt < self.retries:
                wait = retry_after_seconds(r.headers.get("retry-after"))
                wait = self.backoff * 2 ** attempt if wait is None else wait
                wait = min(wait, self.max_retry_wait)
                log.info("%s %s: 503, retry %d/%d in %.2f s", method, path, attempt + 1, self.retries, wait)
                self._sleep(wait)
                continue
            break
        try:
            body = r.json()
        except ValueError:
            body = None
        if r.is_success:
            return body
        p = problem_of(body)
        raise LampApiError(r.status_code, str(p.get("code", "HTTP_ERROR")), str(p.get("detail", r.text[:500])), p)

    # ------------------------------------------------------------------ API
    def query(self, site_id: str, *, start: Mapping[str, Any], text: str | None = None,
              embedding: list[float] | None = None, image: str | None = None,
              options: Mapping[str, Any] | None = None, client_id: str | None = None) -> Answer:
        """``POST /v1/query``: exactly one of ``text``, ``embedding`` or ``image`` (base64).

        ``start`` is any start the service takes: ``{"position": {x, y, z}, "yaw": rad}``, a
        ``{"pose": ...}``, or a ``geometry_msgs/PoseStamped`` dict in ``map``
        (:func:`lamp_client.pose_stamped_start`), with ``level_name`` on multi-level sites.
        """
        goal = {k: v for k, v in (("text", text), ("embedding", embedding), ("image", image)) if v is not None}
        body: dict[str, Any] = {"site_id": site_id, "goal": goal, "start": dict(start)}
        if options:
            body["options"] = dict(options)
        if client_id is not None:
            body["client_id"] = client_id
        return Answer.model_validate(self.request("POST", "/v1/query", json=body))

    def sites(self) -> list[Site]:
        """``GET /v1/sites``: the served sites and their levels."""
        return [Site.model_validate(s) for s in self.request("GET", "/v1/sites")["data"]]

    def site(self, site_id: str) -> Site:
        """``GET /v1/sites/{site_id}``."""
        return Site.model_validate(self.request("GET", f"/v1/sites/{site_id}"))

    def ready(self) -> bool:
        """``GET /readyz`` once, without retries: True when maps are loaded."""
        return self._http.get("/readyz").status_code == 200
