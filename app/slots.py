"""The ready markers of ``lamp serve``'s workers: ``/readyz`` of a multi-worker serve is ready only
when every worker is (``app.workers``, module doc).

Each worker holds ``<data_dir>/workers/slot-<i>.lock`` (``app.workers.claim_slot``: an ``flock``, and
the holder's pid written in it) and writes its start-up state to ``slot-<i>.ready.json`` beside it
at every change (:func:`write_marker`, atomic). Another worker reads a slot's state with
:func:`slot_state`: the marker counts only when the pid and process start time it names are those
of the live process that claimed the slot last.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from lamp_core import fsio

log = logging.getLogger("lamp.workers")


def marker_path(directory: Path, slot: int) -> Path:
    """Where the worker in ``slot`` writes its start-up state (module doc)."""
    return Path(directory) / f"slot-{slot}.ready.json"


def process_start(pid: int) -> str | None:
    """An identity of the live process ``pid``: its start time (``/proc/<pid>/stat``, clock ticks
    since boot), so a reused pid is told apart; ``""`` where there is no ``/proc`` but the pid
    exists; None when the process is gone or a zombie."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        if Path("/proc/self/stat").exists():
            return None
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
        return ""
    except OSError:
        return None
    fields = raw.rsplit(")", 1)[-1].split()
    if len(fields) < 20 or fields[0] in ("Z", "X"):
        return None
    return fields[19]


def write_marker(directory: Path, slot: int, state: str, detail: str) -> None:
    """Record this process's start-up ``state`` for ``slot`` (atomic; a failure is logged: the
    serve then stays not ready, which is the safe side)."""
    rec = {"slot": slot, "pid": os.getpid(), "start": process_start(os.getpid()), "state": state,
           "detail": detail, "since": round(time.time(), 3)}
    try:
        fsio.atomic_write_bytes(marker_path(directory, slot), json.dumps(rec).encode(), fsync=False)
    except OSError as e:
        log.warning("cannot write the ready marker of worker slot %d: %s", slot, e)


def remove_marker(directory: Path, slot: int) -> None:
    """Remove ``slot``'s marker if this process wrote it (at shutdown)."""
    path = marker_path(directory, slot)
    try:
        if json.loads(path.read_text()).get("pid") == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def slot_holder(directory: Path, slot: int) -> int | None:
    """The pid written in ``slot``'s lock file by the process that claimed it last (None: none)."""
    try:
        text = (Path(directory) / f"slot-{slot}.lock").read_text().strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


def slot_state(directory: Path, slot: int) -> dict[str, Any]:
    """``{"slot", "pid", "state", "ready", "detail"}`` of ``slot`` as another worker sees it: the
    marker's state when it was written by the live process that claimed the slot last; else
    ``down`` (no live holder: the worker died and is being restarted) or ``starting`` (the holder
    has not written its marker yet; a marker of another process is ignored)."""
    pid = slot_holder(directory, slot)
    start = process_start(pid) if pid is not None else None
    if pid is None or start is None:
        return {"slot": slot, "pid": pid, "state": "down", "ready": False,
                "detail": "no live worker holds this slot (starting, or restarted after it died)"}
    try:
        m = json.loads(marker_path(directory, slot).read_text())
    except (OSError, ValueError):
        m = None
    if not isinstance(m, dict) or m.get("pid") != pid or m.get("start") != start:
        return {"slot": slot, "pid": pid, "state": "starting", "ready": False,
                "detail": "the worker has not reported its state yet"}
    state = str(m.get("state"))
    return {"slot": slot, "pid": pid, "state": state, "ready": state == "ready", "detail": str(m.get("detail", ""))}


def serve_readiness(directory: Path, workers: int, own_slot: int, own: dict[str, Any]) -> dict[str, Any]:
    """Every worker's state: ``{"workers", "ready_workers", "all_ready", "slots": [...]}``.
    ``own`` (``{"state", "detail"}``) is this worker's state, read from memory, not its marker."""
    slots = []
    for i in range(workers):
        if i == own_slot:
            state = str(own["state"])
            slots.append({"slot": i, "pid": os.getpid(), "state": state, "ready": state == "ready",
                          "detail": str(own.get("detail", ""))})
        else:
            slots.append(slot_state(directory, i))
    n = sum(1 for s in slots if s["ready"])
    return {"workers": workers, "ready_workers": n, "all_ready": n == workers, "slots": slots}
