"""The live query feed: every answered ``POST /v1/query`` (request, response) delivered to
subscribers (the viewer's live mode) on one worker thread, through a bounded queue."""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

log = logging.getLogger("lamp.live")

Subscriber = Callable[[dict, dict], None]
"""``callback(request, response)`` (JSON dicts, read-only)."""


class LiveFeed:
    """Delivers (request, response) pairs to subscribers on one worker thread (bounded queue:
    a slow subscriber drops events, never slows queries)."""

    def __init__(self, maxsize: int = 256) -> None:
        self._subs: list[Subscriber] = []
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._thread: threading.Thread | None = None
        self.dropped = 0

    def subscribe(self, callback: Subscriber) -> Callable[[], None]:
        with self._lock:
            self._subs.append(callback)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="lamp-live-feed", daemon=True)
                self._thread.start()

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subs:
                    self._subs.remove(callback)

        return unsubscribe

    def publish(self, request: dict, response: dict) -> None:
        with self._lock:
            if not self._subs:
                return
        try:
            self._queue.put_nowait((request, response))
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            with self._lock:
                subs = list(self._subs)
            for cb in subs:
                try:
                    cb(*item)
                except Exception:  # noqa: BLE001 - a subscriber must not kill the feed
                    log.exception("live-query subscriber failed")
            self._queue.task_done()

    def flush(self, timeout: float = 5.0) -> None:
        """Wait until queued events are delivered (tests)."""
        deadline = time.monotonic() + timeout
        while self._queue.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.005)

    def stop(self) -> None:
        if self._thread is not None:
            try:
                self._queue.put_nowait(None)
            except queue.Full:
                pass
