"""Batching across requests: queries that arrive together for one map run as one batch.

Request threads (FastAPI's worker threads; the event loop is never blocked) hand a query
to :meth:`QueryBatcher.query` and wait for its answer. A worker thread takes the oldest
waiting query, then gathers more until ``max_batch`` are waiting or ``max_wait_ms`` have
passed since the oldest one *arrived* (queries that queued while a batch was running are
not held again), groups them by map and answers each group with one
``LampMap.query_batch`` call: the coarse stage as one matrix product for all goals, the
fine stage as one batched field pass (:meth:`lamp_core.planner.Planner.query_batch`). The
answers are those of unbatched queries; a query that fails gets its own exception, the
others of its batch are answered.

The worker threads are the only ones doing torch work for queries, so the torch intra-op
thread count set for the service (``LAMP_TORCH_THREADS``) is all the threads queries use,
whatever the number of concurrent requests.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger("lamp.batcher")


@dataclass
class _Item:
    lamp_map: Any
    goal: np.ndarray
    start_pose: np.ndarray
    options: dict[str, Any]
    future: Future = field(default_factory=Future)
    arrived: float = field(default_factory=time.monotonic)


class QueryBatcher:
    """A bounded-wait queue of queries answered in batches by ``workers`` threads.

    Args:
        max_batch: most queries in one batch.
        max_wait_ms: longest a query waits for others to join its batch (0: no waiting; a
            batch is whatever has queued meanwhile).
        workers: threads answering batches (each runs torch with the service's thread count).
    """

    def __init__(self, max_batch: int = 16, max_wait_ms: float = 2.0, workers: int = 1) -> None:
        if not (isinstance(max_batch, int) and max_batch >= 1):
            raise ValueError(f"max_batch must be an integer >= 1, got {max_batch!r}")
        if not (max_wait_ms >= 0):
            raise ValueError(f"max_wait_ms must be >= 0, got {max_wait_ms!r}")
        if not (isinstance(workers, int) and workers >= 1):
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        self.max_batch = max_batch
        self.max_wait = max_wait_ms / 1e3
        self._queue: queue.Queue[_Item | None] = queue.Queue()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._workers = workers
        self._stopped = False
        self.batches = 0
        self.queries = 0
        self.max_hold_ms = 0.0
        """Longest time (ms) any query was held waiting for its batch to fill (after it
        arrived or after a worker became free, whichever was later)."""
        self.sizes: dict[int, int] = {}
        """How many batches had each size."""

    # ------------------------------------------------------------------ client side
    def submit(self, lamp_map, goal: np.ndarray, start_pose: np.ndarray, **options) -> Future:
        """Queue one query; the future resolves to its ``QueryResult`` or its exception."""
        self._ensure_started()
        item = _Item(lamp_map, goal, start_pose, options)
        self._queue.put(item)
        return item.future

    def query(self, lamp_map, goal: np.ndarray, start_pose: np.ndarray, **options):
        """Answer one query through a batch (blocking the calling thread, not the event loop)."""
        return self.submit(lamp_map, goal, start_pose, **options).result()

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"batches": self.batches, "queries": self.queries, "max_batch": self.max_batch,
                    "max_wait_ms": self.max_wait * 1e3, "max_hold_ms": round(self.max_hold_ms, 3),
                    "mean_batch": round(self.queries / self.batches, 2) if self.batches else None,
                    "sizes": dict(sorted(self.sizes.items()))}

    def stop(self) -> None:
        """Finish the queued queries, then stop the workers."""
        with self._lock:
            self._stopped = True
            threads = list(self._threads)
        for _ in threads:
            self._queue.put(None)
        for t in threads:
            t.join(10)

    # ------------------------------------------------------------------ worker side
    def _ensure_started(self) -> None:
        with self._lock:
            if self._stopped:
                raise RuntimeError("the query batcher is stopped")
            if not self._threads:
                for i in range(self._workers):
                    t = threading.Thread(target=self._run, name=f"lamp-batcher-{i}", daemon=True)
                    t.start()
                    self._threads.append(t)

    def _gather(self, first: _Item) -> list[_Item]:
        """``first`` plus what joins it before its deadline (or until the batch is full)."""
        ready = time.monotonic()
        batch = [first]
        deadline = max(first.arrived, ready) + self.max_wait
        while len(batch) < self.max_batch:
            try:  # whatever is already waiting joins at once
                item = self._queue.get_nowait()
            except queue.Empty:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                try:
                    item = self._queue.get(timeout=left)
                except queue.Empty:
                    break
            if item is None:  # stop: put the sentinel back for this worker's loop
                self._queue.put(None)
                break
            batch.append(item)
        hold = (time.monotonic() - max(first.arrived, ready)) * 1e3
        with self._lock:
            self.max_hold_ms = max(self.max_hold_ms, hold)
        return batch

    def _run(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = self._gather(first)
            with self._lock:
                self.batches += 1
                self.queries += len(batch)
                self.sizes[len(batch)] = self.sizes.get(len(batch), 0) + 1
            groups: dict[int, list[_Item]] = {}
            for it in batch:
                groups.setdefault(id(it.lamp_map), []).append(it)
            for items in groups.values():
                self._answer(items)
            if len(batch) >= max(4, self.max_batch // 2) and self._queue.empty():
                from .registry import release_free_heap

                release_free_heap()  # a burst ended: its answers' memory goes back to the OS

    @staticmethod
    def _answer(items: list[_Item]) -> None:
        lamp_map = items[0].lamp_map
        try:
            results = lamp_map.query_batch([(it.goal, it.start_pose, it.options) for it in items])
        except BaseException as e:  # noqa: BLE001 - the batch call itself failed: answer one by one
            log.warning("batch of %d failed (%s: %s); answering its queries one by one", len(items),
                        type(e).__name__, e)
            results = []
            for it in items:
                try:
                    results.append(lamp_map.query(it.goal, it.start_pose, **it.options))
                except BaseException as e1:  # noqa: BLE001
                    results.append(e1)
        for it, res in zip(items, results):
            if isinstance(res, BaseException):
                it.future.set_exception(res)
            else:
                it.future.set_result(res)
