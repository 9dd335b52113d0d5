"""Graceful drain on SIGTERM (``LAMP_DRAIN_S``, then ``LAMP_GRACEFUL_TIMEOUT_S``).

What an orchestrator's stop (Docker, Kubernetes, systemd: SIGTERM, then SIGKILL after a grace
period) meets:

1. **Drain** (``LAMP_DRAIN_S``, 3 s by default): the port stays open. Requests already in
   flight run on; every new request, ``/readyz`` included, is answered ``503 SHUTTING_DOWN``
   with ``Retry-After: 1`` and ``Connection: close`` (``/livez``, ``/healthz`` and
   ``/metrics`` still answer), so a load balancer takes the replica out and clients retry
   elsewhere instead of meeting a refused connection.
2. **Shutdown**: uvicorn's own, as if the signal had just come: the listener closes, idle
   connections are closed, in-flight requests get up to ``LAMP_GRACEFUL_TIMEOUT_S``
   (uvicorn's ``timeout_graceful_shutdown``) to finish, then the lifespan's shutdown runs.

The handler is installed in the lifespan of each server process (each worker of
``--workers N``: the supervisor passes SIGTERM on to them), chained in front of uvicorn's. A
second SIGTERM, or SIGINT (Ctrl-C), skips the drain.
"""

from __future__ import annotations

import logging
import signal
import threading
from typing import TYPE_CHECKING

from .errors import send_problem

if TYPE_CHECKING:
    from starlette.types import ASGIApp, Receive, Scope, Send

log = logging.getLogger("lamp.drain")

STILL_ANSWERED = ("/livez", "/healthz", "/metrics")
"""Paths answered as usual while draining (liveness, and what monitoring reads)."""
DRAIN_RETRY_AFTER_S = 1


class Drain:
    """The drain state of one app: ``draining`` is set on the first SIGTERM."""

    def __init__(self, seconds: float) -> None:
        self.seconds = float(seconds)
        self.draining = threading.Event()
        self._previous = None
        self._timer: threading.Timer | None = None

    def install(self) -> bool:
        """Chain the SIGTERM handler in front of the server's (only possible on the main thread:
        under a test client the lifespan runs elsewhere, and nothing is installed)."""
        if self.seconds <= 0 or threading.current_thread() is not threading.main_thread():
            return False
        previous = signal.getsignal(signal.SIGTERM)
        if not callable(previous):
            return False  # no server handler to hand over to (not under uvicorn)
        self._previous = previous
        signal.signal(signal.SIGTERM, self._on_sigterm)
        return True

    def _on_sigterm(self, sig, frame) -> None:
        if self.draining.is_set():  # a second SIGTERM: stop now
            self._hand_over(sig, frame)
            return
        self.draining.set()
        log.info("SIGTERM: draining for %.1f s (new requests get 503 SHUTTING_DOWN), then shutting down",
                 self.seconds)
        self._timer = threading.Timer(self.seconds, self._hand_over, (sig, frame))
        self._timer.daemon = True
        self._timer.start()

    def _hand_over(self, sig, frame) -> None:
        if self._timer is not None:
            self._timer.cancel()
        previous, self._previous = self._previous, None
        if previous is not None:
            log.info("drain over: shutting down (in-flight requests get up to the graceful timeout)")
            previous(sig, frame)  # uvicorn's handle_exit: sets its exit flag (thread-safe)


class DrainMiddleware:
    """While the app drains, new requests (other than :data:`STILL_ANSWERED`) get ``503
    SHUTTING_DOWN``; requests that came in before go on."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        drain = getattr(getattr(scope.get("app"), "state", None), "drain", None)
        if (scope["type"] != "http" or drain is None or not drain.draining.is_set()
                or scope.get("path") in STILL_ANSWERED):
            await self.app(scope, receive, send)
            return
        await send_problem(scope, send, 503, "SHUTTING_DOWN",
                           f"the service is shutting down; retry in {DRAIN_RETRY_AFTER_S} s (on another replica)",
                           ((b"retry-after", str(DRAIN_RETRY_AFTER_S).encode()),))
