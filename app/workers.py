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

**Ready means every worker is ready** (:func:`app.slots.serve_readiness`). Each worker loads the maps
itself after the fork, and the kernel hands each health check to whichever worker accepts it, so
one worker's readiness says nothing of the others'. Each worker therefore writes its start-up
state to ``<data_dir>/workers/slot-<i>.ready.json`` (atomically, at every change of state), with
its pid and the process's start time; ``/readyz`` answers 200 only when this worker is ready
*and* every slot's marker says ``ready`` and was written by the process that holds the slot's
lock now (pid and start time checked against ``/proc``). A marker of a dead worker, of its
predecessor in a restarted slot or of an earlier ``lamp serve`` never counts; until the slot's
current worker reports ready, ``/readyz`` answers ``503 NOT_READY`` with state
``waiting_for_workers`` on every worker. ``/healthz`` lists every slot's state. (The markers:
:mod:`app.slots`.)

**Forked after pre-loading** (:func:`serve_workers`): the supervisor imports torch, the
service and the text tower once, then forks the workers (uvicorn's supervisor with the
``fork`` start method instead of ``spawn``), so the pages those imports wrote are shared
copy-on-write instead of copied per worker; the maps' coarse caches are memory-mapped files
(one page-cache copy for all). Nothing runs a thread or touches a device before the fork: the
database, the maps, the viewer and torch's thread pools start in each worker.

**How many** (:func:`default_workers`, when ``--workers``/``LAMP_WORKERS`` is not given): one
per core up to :data:`MAX_DEFAULT_WORKERS`, fewer when half the available memory does not hold
that many workers of :data:`WORKER_MB` plus their map budget (``LAMP_MAP_MEMORY_MB``, else
:data:`DEFAULT_MAPS_MB`), and 1 on a GPU device or a single core.
"""

from __future__ import annotations

import fcntl
import importlib
import logging
import os
from pathlib import Path
from typing import Any

from lamp_core import threads

from .logs import configure_logging
from .slots import marker_path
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
        try:  # the ready marker of this slot's predecessor (dead: it held the lock) is void
            marker_path(directory, i).unlink()
        except FileNotFoundError:
            pass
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


# ---------------------------------------------------------------------- how many workers
MAX_DEFAULT_WORKERS = 4
"""Most workers :func:`default_workers` picks (more need ``--workers``)."""
WORKER_MB = 450
"""Memory a worker adds beyond the first, without its maps (MiB): the small demo measured at
about 380 MB of private memory per forked worker (benchmarks/results/memory_small_after.md),
rounded up."""
DEFAULT_MAPS_MB = 256
"""Map memory assumed per worker when ``LAMP_MAP_MEMORY_MB`` is not set (MiB)."""
MEMORY_SHARE = 0.5
"""Share of the available memory the default workers may plan to use."""


def available_memory_mb() -> float | None:
    """``MemAvailable`` of ``/proc/meminfo``, or the cgroup's headroom when that is smaller (MiB);
    None where neither can be read."""
    out = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                out = int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
            head = (int(limit) - used) / (1 << 20)
            out = head if out is None else min(out, head)
    except (OSError, ValueError):
        pass
    return out


def default_workers(cores: int, memory_mb: float | None, map_memory_mb: int | None = None,
                    device: str = "cpu") -> tuple[int, str]:
    """The worker count ``lamp serve`` uses when none is given, and why (module doc)."""
    if not device.startswith("cpu"):
        return 1, f"device {device}: one process per accelerator"
    if cores < 2:
        return 1, "one core"
    n = min(cores, MAX_DEFAULT_WORKERS)
    why = f"{cores} cores" + (f" (at most {MAX_DEFAULT_WORKERS} by default)" if cores > MAX_DEFAULT_WORKERS else "")
    if memory_mb is not None:
        per = WORKER_MB + (map_memory_mb or DEFAULT_MAPS_MB)
        fit = max(1, int(memory_mb * MEMORY_SHARE // per))
        if fit < n:
            n, why = fit, f"{memory_mb:.0f} MiB available: {fit} worker(s) of {per} MiB in half of it"
    return n, why


def resolve_workers(settings: Settings, given: bool) -> Settings:
    """``settings`` with the worker count of :func:`default_workers` unless one was given."""
    if given:
        return settings

    n, why = default_workers(threads.available_cores(), available_memory_mb(), settings.map_memory_mb, settings.device)
    log.info("%d worker process(es) (%s; --workers or LAMP_WORKERS to choose)", n, why)
    return settings.model_copy(update={"workers": n})


# ---------------------------------------------------------------------- forked workers
PRELOAD = ("torch", "app.main", "app.services", "app.workers", "lamp_core.bundle", "lamp_core.lampmap",
           "lamp_core.query", "lamp_core.site", "lamp_core.encoders", "lamp_core.minilm", "tokenizers",
           "safetensors.torch", "uvloop", "httptools")
"""Modules the supervisor imports before it forks the workers (their pages are then shared)."""


def preload(viewer: bool = False) -> list[str]:
    """Import :data:`PRELOAD` (and the viewer's modules); returns those that could not be."""
    missing = []
    for name in PRELOAD + (("web.viewer",) if viewer else ()):
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - optional (uvloop) or absent (web/): the worker imports what it needs
            missing.append(name)
    return missing


def serve_workers(settings: Settings, common: dict[str, Any]) -> None:
    """Run ``settings.workers`` workers on one socket: uvicorn's supervisor (restarts, signals),
    its workers forked after :func:`preload` where the platform forks (else spawned)."""
    import multiprocessing

    import uvicorn
    import uvicorn._subprocess as subprocess_mod

    if "fork" in multiprocessing.get_all_start_methods() and hasattr(subprocess_mod, "spawn"):
        from prometheus_client import values

        # prometheus-client picks its value class when imported; the supervisor may have imported it
        # before PROMETHEUS_MULTIPROC_DIR was set (app.metrics.prepare_multiprocess_dir), and forked
        # workers inherit that choice: pick again now that the variable is set.
        values.ValueClass = values.get_value_class()
        preload(settings.viewer)
        import gc

        gc.collect()
        gc.freeze()  # the pre-loaded objects are never scanned by a worker's GC: their pages stay shared
        subprocess_mod.spawn = multiprocessing.get_context("fork")  # type: ignore[attr-defined]
    uvicorn.run("app.workers:create_worker_app", factory=True, workers=settings.workers, **common)
