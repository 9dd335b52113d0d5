"""``/readyz`` of a multi-worker ``lamp serve`` (issue 24): ready only when every worker is. Each
worker writes its start-up state to a marker beside its slot lock; a marker counts only when the
live process that holds the slot now wrote it (``app.slots.slot_state``)."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app import slots
from app.main import create_app

HELPER = """
import sys
from pathlib import Path
from app.workers import claim_slot
from app.slots import write_marker
d = Path(sys.argv[1])
slot = claim_slot(d, int(sys.argv[2]))
print(slot, flush=True)
for line in sys.stdin:
    state, _, detail = line.strip().partition(" ")
    write_marker(d, slot, state, detail)
    print("ok", flush=True)
"""


class Worker:
    """Another worker process: claims a slot in ``directory``, then writes the states it is sent."""

    def __init__(self, directory: Path, workers_n: int = 2):
        self.proc = subprocess.Popen([sys.executable, "-c", HELPER, str(directory), str(workers_n)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.slot = int(self.proc.stdout.readline())

    def say(self, state: str, detail: str = "") -> None:
        self.proc.stdin.write(f"{state} {detail}\n")
        self.proc.stdin.flush()
        assert self.proc.stdout.readline().strip() == "ok"

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(10)  # reaped: its pid is gone


@pytest.fixture
def hold_slot0(tmp_path):
    """This test holds ``slot-0.lock`` (as the worker in slot 0 would), so helpers get slot 1."""
    d = tmp_path / "data" / "workers"
    d.mkdir(parents=True)
    fd = os.open(d / "slot-0.lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, f"{os.getpid()}\n".encode())
    yield d
    os.close(fd)


def test_process_start_tells_live_processes_from_gone_and_zombies():
    assert slots.process_start(os.getpid())
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    done.wait()
    assert slots.process_start(done.pid) is None  # gone (reaped)
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and slots.process_start(zombie.pid) is not None:
        time.sleep(0.05)  # exited but not reaped: a zombie until wait()
    assert slots.process_start(zombie.pid) is None
    zombie.wait()


def test_a_slot_counts_only_the_marker_of_its_live_holder(hold_slot0):
    d = hold_slot0
    # A marker left by an earlier run, with nobody holding slot 1.
    slots.marker_path(d, 1).write_text(json.dumps({"slot": 1, "pid": os.getpid(), "state": "ready",
                                                     "start": slots.process_start(os.getpid())}))
    assert slots.slot_state(d, 1)["state"] == "down"
    w = Worker(d)
    try:
        assert w.slot == 1
        assert not slots.marker_path(d, 1).exists()  # claiming the slot voids its predecessor's marker
        assert slots.slot_state(d, 1) == {"slot": 1, "pid": w.proc.pid, "state": "starting", "ready": False,
                                            "detail": "the worker has not reported its state yet"}
        w.say("loading", "loading maps")
        s = slots.slot_state(d, 1)
        assert (s["state"], s["ready"], s["detail"], s["pid"]) == ("loading", False, "loading maps", w.proc.pid)
        own_ready = {"state": "ready", "detail": "1 map(s) loaded"}
        r = slots.serve_readiness(d, 2, 0, own_ready)
        assert (r["all_ready"], r["ready_workers"], r["workers"]) == (False, 1, 2)
        w.say("ready", "1 map(s) loaded")
        r = slots.serve_readiness(d, 2, 0, own_ready)
        assert r["all_ready"] and r["ready_workers"] == 2 and [s["pid"] for s in r["slots"]] == [os.getpid(), w.proc.pid]
        assert not slots.serve_readiness(d, 2, 0, {"state": "loading", "detail": ""})["all_ready"]  # this one too
        assert not slots.serve_readiness(d, 3, 0, own_ready)["all_ready"]  # slot 2 never started
        marker = slots.marker_path(d, 1).read_text()
    finally:
        w.kill()
    # The worker died; its marker still says ready, and does not count.
    assert json.loads(slots.marker_path(d, 1).read_text())["state"] == "ready"
    assert slots.slot_state(d, 1)["state"] == "down"
    # Its successor in the slot: the old marker is gone; a marker naming another process never counts.
    w2 = Worker(d)
    try:
        assert w2.slot == 1 and slots.slot_state(d, 1)["state"] == "starting"
        forged = {**json.loads(marker), "pid": w2.proc.pid}  # the right pid, another process's start time
        slots.marker_path(d, 1).write_text(json.dumps(forged))
        assert slots.slot_state(d, 1)["state"] == "starting"
        w2.say("ready")
        assert slots.slot_state(d, 1)["ready"]
    finally:
        w2.kill()


def test_readyz_and_healthz_wait_for_every_worker(make_settings, hold_slot0):
    d = hold_slot0
    app = create_app(make_settings(workers=2, worker_slot=0))
    w = Worker(d)
    try:
        with TestClient(app, raise_server_exceptions=False) as client:
            assert app.state.services.readiness.wait(60)
            mine = json.loads(slots.marker_path(d, 0).read_text())
            assert (mine["pid"], mine["state"]) == (os.getpid(), "ready")
            w.say("loading", "loading maps from the database")
            r = client.get("/readyz")
            assert r.status_code == 503 and r.headers["retry-after"] == "1"
            body = r.json()
            assert (body["code"], body["state"]) == ("NOT_READY", "waiting_for_workers")
            assert "1 of 2 workers ready" in body["detail"] and f"worker 1 (pid {w.proc.pid}): loading" in body["detail"]
            assert [s["state"] for s in body["workers"]["slots"]] == ["ready", "loading"]
            h = client.get("/healthz").json()
            assert h["ready"] and not h["serve_ready"] and h["worker"]["ready_workers"] == 1
            assert h["worker"]["slots"][1]["pid"] == w.proc.pid

            w.say("ready", "1 map(s) loaded")
            r = client.get("/readyz")
            assert r.status_code == 200 and r.json()["workers"] == {"workers": 2, "ready_workers": 2}
            assert client.get("/healthz").json()["serve_ready"]

            w.kill()  # a worker that died: not ready until its slot's new worker says so
            body = client.get("/readyz").json()
            assert body["state"] == "waiting_for_workers" and body["workers"]["slots"][1]["state"] == "down"
            assert "worker 1 (pid " in body["detail"]
        assert not slots.marker_path(d, 0).exists()  # removed at shutdown
    finally:
        if w.proc.poll() is None:
            w.kill()


def test_one_process_is_ready_on_its_own(empty_client):
    r = empty_client.get("/readyz")
    assert r.status_code == 200 and r.json()["workers"] is None
    h = empty_client.get("/healthz").json()
    assert h["serve_ready"] and h["worker"]["slots"] is None and h["worker"]["ready_workers"] is None
