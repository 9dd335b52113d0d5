"""Retries of one HTTP call: which failures are retried, how long to wait, when to give up.

Built on `stamina <https://stamina.hynek.me>`_ (a maintained wrapper of Tenacity: the retry loop,
attempt and time limits, sync and async alike, logging/Prometheus instrumentation). The decision
and the wait of each retry are ours (:class:`RetryBudget`): exponential backoff with full jitter,
or the server's ``Retry-After``, and never a wait that would end past the call's time budget,
so a call's total time is bounded by ``total_s`` plus one request's timeout.

Retried: connection errors, timeouts (connect, read, write, pool), a connection closed with no
answer, and the answers 429, 502, 503 and 504 (with ``Retry-After`` when it comes). Nothing else:
a 4xx problem is the same on every try.
"""

from __future__ import annotations

import email.utils
import logging
import random
import time
from collections.abc import Callable
from dataclasses import dataclass

import httpx

log = logging.getLogger("lamp_client")

RETRY_STATUSES = frozenset({429, 502, 503, 504})
RETRY_ERRORS: tuple[type[Exception], ...] = (httpx.TimeoutException, httpx.NetworkError, httpx.RemoteProtocolError)


@dataclass(frozen=True)
class RetryPolicy:
    """``attempts``: tries in all (1: no retry). ``total_s``: the most seconds all tries and waits of
    one call take together (a retry whose wait would end later is not made). The n-th wait is
    ``min(wait_max, wait_initial * 2 ** (n - 1))`` plus a uniform jitter of up to ``jitter`` s, or
    the answer's ``Retry-After`` capped at ``max_retry_after``."""

    attempts: int = 4
    total_s: float = 30.0
    wait_initial: float = 0.5
    wait_max: float = 8.0
    jitter: float = 0.5
    max_retry_after: float = 30.0

    def __post_init__(self):
        if self.attempts < 1 or self.total_s <= 0 or min(self.wait_initial, self.wait_max, self.jitter,
                                                         self.max_retry_after) < 0:
            raise ValueError(f"bad retry policy: {self}")


@dataclass(frozen=True)
class RetryEvent:
    """What :class:`RetryBudget` tells ``on_retry`` before it waits: the call, the try that failed
    (1-based), why (an exception name or the status) and the wait in seconds."""

    method: str
    path: str
    attempt: int
    reason: str
    wait_s: float


class RetryableStatus(Exception):
    """Raised inside a try for an answer with a retried status; carries the response."""

    def __init__(self, response: httpx.Response):
        super().__init__(f"HTTP {response.status_code}")
        self.response = response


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


class RetryBudget:
    """One call's retry decisions, as a stamina backoff hook: returns False (give up) or the wait."""

    def __init__(self, policy: RetryPolicy, method: str, path: str,
                 on_retry: Callable[[RetryEvent], None] | None = None, *,
                 clock: Callable[[], float] = time.monotonic, rng: random.Random | None = None):
        self.policy, self.method, self.path, self.on_retry = policy, method, path, on_retry
        self.clock, self.rng = clock, rng or random.Random()
        self.started, self.failures = clock(), 0

    def __call__(self, exc: Exception) -> bool | float:
        if isinstance(exc, RetryableStatus):
            reason = str(exc.response.status_code)
            after = retry_after_seconds(exc.response.headers.get("retry-after"))
        elif isinstance(exc, RETRY_ERRORS):
            reason, after = type(exc).__name__, None
        else:
            return False
        self.failures += 1
        p = self.policy
        if after is not None:
            wait = min(after, p.max_retry_after)
        else:
            wait = min(p.wait_max, p.wait_initial * 2 ** (self.failures - 1)) + self.rng.uniform(0, p.jitter)
        if self.failures >= p.attempts or self.clock() - self.started + wait > p.total_s:
            return False
        log.info("%s %s: %s, retry %d/%d in %.2f s", self.method, self.path, reason, self.failures,
                 p.attempts - 1, wait)
        if self.on_retry is not None:
            self.on_retry(RetryEvent(self.method, self.path, self.failures, reason, wait))
        return float(wait)

    def stamina_kw(self) -> dict:
        """Arguments of ``stamina.retry_context`` (the limits are also stamina's, as a backstop)."""
        return {"on": self, "attempts": self.policy.attempts, "timeout": self.policy.total_s}
