"""The live fleet feed: the last N queries sent to ``POST /v1/query``, shared by every browser.

One subscription to the backend, one bounded list (newest first), one worker thread that
draws: the service's thread only puts the (request, response) pair in a queue, so its answer
is never delayed, changed or failed by the viewer. Each browser session listens and draws
the entries of the level it shows.
"""

from __future__ import annotations

import collections
import itertools
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from .convert import response_level, response_site

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LiveEntry:
    """One answered fleet query (the dicts exactly as the service returned them)."""

    seq: int
    """Arrival number (unique, increasing)."""
    request: dict
    response: dict
    received: float
    """Unix time it reached the viewer."""
    site_id: str | None
    level: str | None
    query_id: Any
    client_id: str | None
    """The request's optional ``client_id`` (robot id)."""

    @property
    def text(self) -> str:
        return ((self.request or {}).get("goal") or {}).get("text") or "(embedding)"

    @property
    def score(self) -> float | None:
        s = (self.response.get("goal") or {}).get("score")
        return float(s) if isinstance(s, (int, float)) else None

    def row(self) -> str:
        """One line for the live list: time, robot, goal text, score, site/level."""
        who = self.client_id or "—"
        sc = f"{self.score:.3f}" if self.score is not None else "?"
        t = time.strftime("%H:%M:%S", time.localtime(self.received))
        return f"{t} [{who}] '{self.text}' → {sc} ({self.site_id}/{self.level})"


def _client_id(request: dict, response: dict) -> str | None:
    cid = (request or {}).get("client_id") or (response or {}).get("client_id")
    return str(cid) if cid else None


class LiveFleet:
    """Subscribes to ``backend.subscribe`` and keeps the newest ``keep`` entries."""

    def __init__(self, backend: Any, keep: int) -> None:
        self.backend = backend
        self.keep = int(keep)
        self.entries: collections.deque[LiveEntry] = collections.deque(maxlen=self.keep)
        """Newest first."""
        self._lock = threading.Lock()
        self._listeners: list[Callable[[list[LiveEntry]], None]] = []
        self._own_ids: collections.deque = collections.deque(maxlen=256)
        self._own_threads: set[int] = set()
        self._inbox: queue.Queue = queue.Queue()
        self._pending = 0
        self._seq = itertools.count(1)
        self._worker: threading.Thread | None = None
        self._unsubscribe: Callable[[], None] | None = None

    # ------------------------------------------------------------------ subscription
    @property
    def on(self) -> bool:
        return self._unsubscribe is not None

    def start(self) -> None:
        with self._lock:
            if self._unsubscribe is not None:
                return
            if self._worker is None:
                self._worker = threading.Thread(target=self._loop, name="lamp-viewer-live", daemon=True)
                self._worker.start()
            self._unsubscribe = self.backend.subscribe(self._on_query)

    def stop(self) -> None:
        with self._lock:
            unsub, self._unsubscribe = self._unsubscribe, None
            worker, self._worker = self._worker, None
        if unsub is not None:
            unsub()
        if worker is not None:
            self._inbox.put(None)
            worker.join(timeout=5.0)

    def listen(self, fn: Callable[[list[LiveEntry]], None]) -> Callable[[], None]:
        """Call ``fn(entries)`` (newest first) after every change; returns a remover."""
        with self._lock:
            self._listeners.append(fn)

        def remove() -> None:
            with self._lock:
                if fn in self._listeners:
                    self._listeners.remove(fn)
        return remove

    def snapshot(self) -> list[LiveEntry]:
        with self._lock:
            return list(self.entries)

    def find(self, seq: int) -> LiveEntry | None:
        return next((e for e in self.snapshot() if e.seq == seq), None)

    # ------------------------------------------------------------------ own queries
    def own_query(self):
        """Context for a query the viewer itself sends: its answer is not a fleet query."""
        fleet = self

        class _Own:
            def __enter__(self):
                with fleet._lock:
                    fleet._own_threads.add(threading.get_ident())

            def __exit__(self, *exc):
                with fleet._lock:
                    fleet._own_threads.discard(threading.get_ident())
        return _Own()

    def mark_own(self, query_id: Any) -> None:
        if query_id is None:
            return
        with self._lock:
            self._own_ids.append(query_id)
            kept = [e for e in self.entries if e.query_id != query_id]
            changed = len(kept) != len(self.entries)
            if changed:
                self.entries.clear()
                self.entries.extend(kept)
        if changed:
            self._notify()

    # ------------------------------------------------------------------ worker
    def _on_query(self, request: dict, response: dict) -> None:
        """Subscriber callback on the service's thread: filter, queue, return."""
        try:
            with self._lock:
                if threading.get_ident() in self._own_threads:
                    return
                if not isinstance(response, dict) or "goal" not in response:
                    return
                if response.get("query_id") is not None and response["query_id"] in self._own_ids:
                    return
                self._pending += 1
            self._inbox.put((request, response, time.time()))
        except Exception:  # noqa: BLE001 - never raise into the service
            log.exception("viewer could not take a live query")

    def _loop(self) -> None:
        while True:
            item = self._inbox.get()
            if item is None:
                return
            request, response, received = item
            try:
                entry = LiveEntry(seq=next(self._seq), request=request, response=response, received=received,
                                  site_id=response_site(request, response), level=response_level(request, response),
                                  query_id=response.get("query_id"), client_id=_client_id(request, response))
                with self._lock:
                    own = entry.query_id is not None and entry.query_id in self._own_ids
                    if self._unsubscribe is not None and not own:
                        self.entries.appendleft(entry)
                if not own:
                    self._notify()
            except Exception:  # noqa: BLE001 - one bad answer must not stop live mode
                log.exception("viewer could not take a live query")
            finally:
                with self._lock:
                    self._pending -= 1

    def _notify(self) -> None:
        entries = self.snapshot()
        with self._lock:
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(entries)
            except Exception:  # noqa: BLE001 - one browser must not break the others
                log.exception("a viewer session could not draw the live fleet")

    def wait(self, timeout: float = 5.0) -> bool:
        """Block until every live query received so far is listed and drawn (True) or timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if self._pending <= 0:
                    return True
            time.sleep(0.01)
        return False
