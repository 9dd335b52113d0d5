"""Several worker processes behind one port: ``lamp serve --workers N`` (``LAMP_WORKERS``).

One Python process answers queries on about one core at most: planning, answer building and
the HTTP stack are Python that holds the GIL. With ``N > 1`` uvicorn's supervisor binds the
port once and runs ``N`` worker processes that accept on it (the kernel spreads the
connections), restarting any that dies. Each worker is a full service on the **same data dir
and database**, exactly like the replicas of docs/scale-out.md, so what keeps replicas
consistent keeps workers consistent:

- migrations and the demo build run under the database's ``exclusive`` locks (one worker
  builds the demo, the others report ``waiting_for_demo`` and then load it);
- a map imported, replaced or deleted through one worker reaches the others through
  :class:`app.sharing.MapSync` (at most ``LAMP_SYNC_INTERVAL_S`` later; the workers of one
  ``lamp serve`` default to 0.5 s);
- map copies are written through staging directories held locked while in use, so one
  worker's crash recovery never removes what another is writing.

Each worker claims a **slot** ``0..N-1`` (an ``flock`` on ``<data_dir>/workers/slot-<i>.lock``
held for the process's lifetime; a restarted worker takes the slot its predecessor left).
Only slot 0 starts the 3D viewer (one viewer port), so the viewer's live list shows the
queries that worker answered. ``/metrics`` covers every worker in one scrape
(prometheus-client's multiprocess mode, ``app.metrics``); ``/healthz`` names the worker's slot
and pid.

Memory: every worker holds its own copy of torch, the text encoder and the maps (about
0.9–1.3 GB RSS each with the small demo); the default stays one worker.
"""

from __future__ import annotations

import fcntl
import logging
import os
from pathlib import Path
from typing import Any

from .logs import configure_logging
from .settings import ENV_PREFIX, Settings, load_settings

log = logging.getLogger("lamp.workers")

WORKER_SYNC_INTERVAL_S = 0.5
"""``LAMP_SYNC_INTERVAL_S`` of the workers of one ``lamp serve`` when it is not set: a swap
through one worker is served by all within about this (one ``SELECT`` on ``map_heads`` per
interval and worker)."""

_slot_fd: int | None = None
"""The open, locked slot file of this process (held until it exits)."""


def env_value(value: Any) -> str:
    """A settings value as its ``LAMP_*`` environment string."""
    if isinstance(value, bool):
        return "1" if value else "0"
    return str(value)


def export_overrides(overrides: dict[str, Any]) -> None:
    """Put command-line overrides into ``LAMP_*`` variables, which the worker processes read
    (they are spawned, and build their settings from the environment)."""
    for name, value in overrides.items():
        if value is not None:
            os.environ[f"{ENV_PREFIX}{name.upper()}"] = env_value(value)


def claim_slot(directory: Path, workers: int) -> int:
    """Lock the first free ``slot-<i>.lock`` (``0 <= i < workers``) in ``directory`` for this
    process's lifetime and return ``i``. Raises RuntimeError when every slot is held."""
    global _slot_fd
    if _slot_fd is not None:
        raise RuntimeError("this process already holds a worker slot")
    directory.mkdir(parents=True, exist_ok=True)
    for i in range(workers):
        fd = os.open(directory / f"slot-{i}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        _slot_fd = fd
        return i
    raise RuntimeError(f"all {workers} worker slots in {directory} are held by live processes "
                       f"(is another `lamp serve` running on this data dir?)")


def worker_settings(settings: Settings, slot: int) -> Settings:
    """The settings of the worker in ``slot``: only slot 0 runs the viewer; the sync interval
    defaults to :data:`WORKER_SYNC_INTERVAL_S`."""
    update: dict[str, Any] = {"worker_slot": slot}
    if slot != 0:
        update["viewer"] = False
    if "sync_interval_s" not in settings.model_fields_set:  # not given (LAMP_SYNC_INTERVAL_S unset)
        update["sync_interval_s"] = WORKER_SYNC_INTERVAL_S
    return settings.model_copy(update=update)


def create_worker_app():
    """uvicorn's app factory in each worker process (``app.workers:create_worker_app``)."""
    from .main import create_app

    settings = load_settings()
    slot = claim_slot(settings.resolved_data_dir / "workers", settings.workers)
    settings = worker_settings(settings, slot)
    configure_logging(settings)
    log.info("worker %d of %d (pid %d)%s", slot, settings.workers, os.getpid(),
             "; runs the viewer" if settings.viewer else "")
    return create_app(settings)
