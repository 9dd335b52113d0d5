"""``LampClient`` and ``AsyncLampClient``: the HTTP calls, with timeouts and bounded retries.

Both share the request bodies, the answer parsing and the retry decisions (:mod:`lamp_client.retry`);
only the transport call differs.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import httpx
import stamina

from ._version import __version__
from .models import Answer, Site, problem_of
from .retry import RetryableStatus, RetryBudget, RetryEvent, RetryPolicy, RETRY_STATUSES

USER_AGENT = f"lamp-client/{__version__} httpx/{httpx.__version__}"


class LampApiError(Exception):
    """An error answer of the service (RFC 9457 problem): ``status``, stable ``code``, ``detail``,
    ``errors`` (JSON pointers into the request) and the whole ``problem``."""

    def __init__(self, status: int, code: str, detail: str, problem: Mapping[str, Any] | None = None):
        super().__init__(f"{status} {code}: {detail}")
        self.status, self.code, self.detail = status, code, detail
        self.problem = dict(problem or {})
        self.errors = list(self.problem.get("errors") or [])


def query_body(site_id: str, *, start: Mapping[str, Any], text: str | None = None,
               embedding: list[float] | None = None, image: str | None = None,
               options: Mapping[str, Any] | None = None, client_id: str | None = None) -> dict[str, Any]:
    """The ``POST /v1/query`` body: exactly one of ``text``, ``embedding`` or ``image`` (base64)."""
    goal = {k: v for k, v in (("text", text), ("embedding", embedding), ("image", image)) if v is not None}
    if len(goal) != 1:
        raise ValueError("give exactly one of text, embedding or image")
    body: dict[str, Any] = {"site_id": site_id, "goal": goal, "start": dict(start)}
    if options:
        body["options"] = dict(options)
    if client_id is not None:
        body["client_id"] = client_id
    return body


def decode(r: httpx.Response) -> Any:
    """The JSON body of a success, or :class:`LampApiError` from the problem."""
    try:
        body = r.json()
    except ValueError:
        body = None
    if r.is_success:
        return body
    p = problem_of(body)
    raise LampApiError(r.status_code, str(p.get("code", "HTTP_ERROR")), str(p.get("detail", r.text[:500])), p)


class _Base:
    """Settings shared by both clients.

    ``timeout``: seconds per request (connect, read, write, pool). ``retry``: a :class:`RetryPolicy`;
    or the shorthands ``retries`` (retries after the first try), ``backoff`` (first wait, s),
    ``max_retry_wait`` (cap of a ``Retry-After``) and ``retry_total_s`` (all tries and waits of one
    call). ``on_retry`` gets a :class:`RetryEvent` before each wait. ``api_key`` is sent as
    ``Authorization: Bearer`` on every request: a read key where the service sets
    ``LAMP_READ_KEYS`` (queries, sites, heatmaps; without one they answer 401 ``UNAUTHORIZED``),
    or an admin key; ``headers``/``transport`` go to httpx.
    """

    def __init__(self, base_url: str, *, timeout: float = 10.0, retries: int = 3, backoff: float = 0.5,
                 max_retry_wait: float = 30.0, retry_total_s: float = 30.0, retry: RetryPolicy | None = None,
                 api_key: str | None = None, headers: Mapping[str, str] | None = None,
                 on_retry: Callable[[RetryEvent], None] | None = None):
        if timeout <= 0 or retries < 0:
            raise ValueError(f"bad client settings: timeout={timeout}, retries={retries}")
        self.retry = retry or RetryPolicy(attempts=retries + 1, wait_initial=backoff, max_retry_after=max_retry_wait,
                                          total_s=retry_total_s)
        self.on_retry = on_retry
        hdrs = {"User-Agent": USER_AGENT, **dict(headers or {})}
        if api_key:
            hdrs["Authorization"] = f"Bearer {api_key}"
        self._http_kw = {"base_url": base_url.rstrip("/"), "timeout": timeout, "headers": hdrs}

    def _budget(self, method: str, path: str) -> RetryBudget:
        return RetryBudget(self.retry, method, path, self.on_retry)


def _check(r: httpx.Response) -> httpx.Response:
    if r.status_code in RETRY_STATUSES:
        raise RetryableStatus(r)
    return r


class LampClient(_Base):
    """A blocking client of one LAMP service (see :class:`_Base` for the settings)."""

    def __init__(self, base_url: str, *, transport: httpx.BaseTransport | None = None, **kw):
        super().__init__(base_url, **kw)
        self._http = httpx.Client(transport=transport, **self._http_kw)

    def __enter__(self) -> "LampClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, **kw) -> Any:
        """One call, retried per :attr:`retry`; the decoded JSON body, or LampApiError / an httpx error."""
        try:
            for attempt in stamina.retry_context(**self._budget(method, path).stamina_kw()):
                with attempt:
                    r = _check(self._http.request(method, path, **kw))
        except RetryableStatus as e:  # out of tries: the last answer's problem
            r = e.response
        return decode(r)

    def query(self, site_id: str, *, start: Mapping[str, Any], **kw) -> Answer:
        """``POST /v1/query`` (arguments of :func:`query_body`). ``start`` is any start the service
        takes, e.g. a ``geometry_msgs/PoseStamped`` dict in ``map`` (:func:`lamp_client.pose_stamped_start`),
        with ``level_name`` on multi-level sites."""
        return Answer.model_validate(self.request("POST", "/v1/query", json=query_body(site_id, start=start, **kw)))

    def sites(self) -> list[Site]:
        """``GET /v1/sites``: the served sites and their levels."""
        return [Site.model_validate(s) for s in self.request("GET", "/v1/sites")["data"]]

    def site(self, site_id: str) -> Site:
        """``GET /v1/sites/{site_id}``."""
        return Site.model_validate(self.request("GET", f"/v1/sites/{site_id}"))

    def ready(self) -> bool:
        """``GET /readyz`` once, without retries: True when maps are loaded."""
        return self._http.get("/readyz").status_code == 200


class AsyncLampClient(_Base):
    """The same calls for asyncio (``async with AsyncLampClient(url) as lamp: await lamp.query(...)``)."""

    def __init__(self, base_url: str, *, transport: httpx.AsyncBaseTransport | None = None, **kw):
        super().__init__(base_url, **kw)
        self._http = httpx.AsyncClient(transport=transport, **self._http_kw)

    async def __aenter__(self) -> "AsyncLampClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def request(self, method: str, path: str, **kw) -> Any:
        try:
            async for attempt in stamina.retry_context(**self._budget(method, path).stamina_kw()):
                with attempt:
                    r = _check(await self._http.request(method, path, **kw))
        except RetryableStatus as e:
            r = e.response
        return decode(r)

    async def query(self, site_id: str, *, start: Mapping[str, Any], **kw) -> Answer:
        body = query_body(site_id, start=start, **kw)
        return Answer.model_validate(await self.request("POST", "/v1/query", json=body))

    async def sites(self) -> list[Site]:
        return [Site.model_validate(s) for s in (await self.request("GET", "/v1/sites"))["data"]]

    async def site(self, site_id: str) -> Site:
        return Site.model_validate(await self.request("GET", f"/v1/sites/{site_id}"))

    async def ready(self) -> bool:
        return (await self._http.get("/readyz")).status_code == 200
