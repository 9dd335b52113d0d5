"""``lamp serve --workers N`` (``app.workers``): slots, per-worker settings, and a real
two-worker server on one port and one SQLite data dir: both workers answer, a swap through
one reaches the other within the bound, and a killed worker is replaced in its slot."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from app import slots, workers
from app.replicas import Replica
from app.settings import load_settings

SITE, LEVEL = "sim-tiny", "L1"
LOAD_ALLOWANCE_S = 15.0
"""Time for a worker to write out and load a tiny bundle on a busy 2-core machine."""


@pytest.fixture
def fresh_slot(monkeypatch):
    monkeypatch.setattr(workers, "_slot_fd", None)
    yield
    if workers._slot_fd is not None:
        os.close(workers._slot_fd)


def test_slots_are_claimed_in_order_and_freed_with_their_process(tmp_path, fresh_slot):
    d = tmp_path / "workers"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from app.workers import claim_slot; print(claim_slot(Path(sys.argv[1]), 2), "
                               "flush=True); time.sleep(60)", str(d)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "0"
        assert workers.claim_slot(d, 2) == 1  # slot 0 is held by the other process
        with pytest.raises(RuntimeError, match="already holds"):
            workers.claim_slot(d, 2)
    finally:
        holder.kill()
        holder.wait()
    os.close(workers._slot_fd)
    workers._slot_fd = None
    assert workers.claim_slot(d, 2) == 0  # the dead holder's slot is free again
    other = subprocess.run([sys.executable, "-c", "import sys; from pathlib import Path; "
                            "from app.workers import claim_slot; claim_slot(Path(sys.argv[1]), 1)", str(d)],
                           capture_output=True, text=True, timeout=60)
    assert other.returncode != 0 and "all 1 worker slots" in other.stderr


def test_worker_settings_viewer_on_slot_zero_only_and_a_short_sync(monkeypatch):
    monkeypatch.delenv("LAMP_SYNC_INTERVAL_S", raising=False)
    s = load_settings(workers=2, viewer=True)
    w0, w1 = workers.worker_settings(s, 0), workers.worker_settings(s, 1)
    assert (w0.viewer, w1.viewer) == (True, False) and (w0.worker_slot, w1.worker_slot) == (0, 1)
    assert w0.sync_interval_s == w1.sync_interval_s == workers.WORKER_SYNC_INTERVAL_S
    monkeypatch.setenv("LAMP_SYNC_INTERVAL_S", "3")
    assert workers.worker_settings(load_settings(workers=2), 1).sync_interval_s == 3.0  # a given interval is kept


def test_workers_share_the_cores_between_their_torch_threads(monkeypatch):
    import app.settings as settings_mod
    import lamp_core.threads as threads

    monkeypatch.setattr(threads, "available_cores", lambda: 8)
    assert settings_mod.load_settings().resolved_torch_threads == threads.SERVE_MAX_THREADS
    assert settings_mod.load_settings(workers=4).resolved_torch_threads == min(2, threads.SERVE_MAX_THREADS)
    assert settings_mod.load_settings(workers=16).resolved_torch_threads == 1
    assert settings_mod.load_settings(workers=16, torch_threads=3).resolved_torch_threads == 3


def test_export_overrides_reach_the_workers_environment(monkeypatch):
    for k in ("LAMP_PORT", "LAMP_VIEWER", "LAMP_WORKERS"):
        monkeypatch.delenv(k, raising=False)
    workers.export_overrides({"port": 8123, "viewer": False, "workers": 3, "device": None})
    assert (os.environ["LAMP_PORT"], os.environ["LAMP_VIEWER"], os.environ["LAMP_WORKERS"]) == ("8123", "0", "3")
    assert "LAMP_DEVICE" not in os.environ
    s = load_settings()
    assert (s.port, s.viewer, s.workers) == (8123, False, 3)


def _health_by_slot(rep: Replica, want: set[int], timeout: float, all_ready: bool = False) -> dict[int, dict]:
    """``/healthz`` of every slot in ``want`` (each request a new connection, which the kernel
    hands to whichever worker accepts it first), waiting until each says ready; ``all_ready``:
    every answer must already say so (``/readyz`` said ready: every worker is)."""
    seen: dict[int, dict] = {}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status, h = rep.get("/healthz", timeout=30)
        if all_ready:
            assert status == 200 and h["ready"] and h["serve_ready"] and h["maps"], h
        if status == 200 and h.get("ready"):
            seen[h["worker"]["slot"]] = h
            if want <= set(seen):
                return seen
        time.sleep(0.05)
    raise AssertionError(f"slots seen ready: {sorted(seen)}, wanted {sorted(want)}\n{rep.log_tail()}")


@pytest.mark.slow
def test_two_workers_answer_on_one_port_follow_swaps_and_replace_a_killed_one(tmp_path, seed_demo, admin_key,
                                                                               clone):
    data = seed_demo(tmp_path / "srv")
    rep = Replica("srv", data, f"sqlite:///{data / 'lamp.db'}",
                  env={"LAMP_WORKERS": "2", "LAMP_DEMO_PRESET": "tiny", "LAMP_ADMIN_KEYS": admin_key}).start()
    try:
        rep.wait_ready(400)
        # /readyz said ready: so has every worker, each serving the demo (issue 24's race).
        health = _health_by_slot(rep, {0, 1}, 300, all_ready=True)
        assert {h["worker"]["workers"] for h in health.values()} == {2}
        assert all(h["worker"]["ready_workers"] == 2 for h in health.values())
        example = json.loads((data / "demo" / "tiny-seed0" / "demo.json").read_text())["example"]
        for _ in range(6):  # the /docs example names the demo site on every worker
            status, spec = rep.get("/openapi.json", timeout=30)
            ex = spec["paths"]["/v1/query"]["post"]["requestBody"]["content"]["application/json"]["examples"]
            assert status == 200 and ex["text_goal"]["value"]["site_id"] == example["site_id"], ex
        assert health[0]["replica"] != health[1]["replica"]  # two processes
        assert [m["version"] for m in health[1]["maps"]] == [1]
        assert all(h["torch_threads"]["threads"] >= 1 for h in health.values())

        src = data / "demo" / "tiny-seed0" / "bundles" / LEVEL
        path = clone(src, data / "in" / "v2", meta={"map_id": "2" * 32, "note": "v2"})
        status, body = rep.put(f"/v1/admin/maps/{SITE}/{LEVEL}", {"path": str(path)},
                               headers={"Authorization": f"Bearer {admin_key}"}, timeout=120)
        assert status == 200 and body["version"] == 2, body
        t_done = time.monotonic()
        # Every worker serves v2 within the sync interval + the load allowance, and none ever
        # goes back to v1 once it has served v2.
        served: dict[str, list[int]] = {}
        both_new_at = None
        while time.monotonic() < t_done + workers.WORKER_SYNC_INTERVAL_S + LOAD_ALLOWANCE_S:
            status, h = rep.get("/healthz", timeout=30)
            assert status == 200, h
            served.setdefault(h["replica"], []).append(h["maps"][0]["version"])
            s, a = rep.post("/v1/query", example, timeout=60)
            assert s == 200, a
            served.setdefault("answers", []).append(a["map_version"])
            if sum(1 for k, v in served.items() if k != "answers" and v[-1] == 2) == 2:
                both_new_at = time.monotonic()
                break
        assert both_new_at is not None, f"not every worker served v2: {served}\n{rep.log_tail()}"
        for k, v in served.items():
            if k != "answers":
                assert v == sorted(v), f"worker {k} went back to an older version: {v}"
        print(f"both workers served v2 {both_new_at - t_done:.2f} s after the PUT returned")

        # kill -9 the worker in slot 1: the supervisor starts another, which takes slot 1.
        pid1 = int(health[1]["replica"].rsplit(":", 1)[1])
        os.kill(pid1, signal.SIGKILL)
        t_kill = time.monotonic()
        while slots.process_start(pid1) is not None and time.monotonic() < t_kill + 30:
            time.sleep(0.02)  # dead (a zombie until the supervisor reaps it)
        not_ready = []
        while time.monotonic() < t_kill + 300:  # /readyz waits for the slot's new worker
            status, r = rep.get("/readyz", timeout=30)
            if status == 200:
                break
            assert status == 503 and r["code"] == "NOT_READY", r
            not_ready.append(r["state"])  # slot 0: waiting_for_workers; the new worker: its own start-up
            time.sleep(0.1)
        assert status == 200 and not_ready and set(not_ready) <= {"waiting_for_workers", "starting", "loading"}, \
            not_ready
        print(f"/readyz 503 {len(not_ready)} times ({sorted(set(not_ready))}), ready again "
              f"{time.monotonic() - t_kill:.1f} s after the kill")
        again = _health_by_slot(rep, {0, 1}, 300, all_ready=True)
        assert again[1]["replica"] != health[1]["replica"] and again[0]["replica"] == health[0]["replica"]
        assert [m["version"] for m in again[1]["maps"]] == [2]  # the new worker loads the current version
    finally:
        rep.stop()
