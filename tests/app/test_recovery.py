"""Clean recovery after a crash (D8): at start-up the service removes what killed processes
left in its data dir — upload scratch dirs, staging and swapped-out directories of map copies
and builds — logs and counts them in /metrics, and never removes anything valid or live."""

from __future__ import annotations

import re
import signal
import socket
import time
from pathlib import Path

import httpx
import pytest

from lamp_core import fsio


def _plant(d: Path, files: dict[str, bytes]) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (d / name).parent.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(data)
    return d


def _metric(text: str, name: str, labels: str = "") -> float:
    m = re.search(rf"^{re.escape(name)}{re.escape(labels)} (\S+)$", text, re.M)
    assert m, f"{name}{labels} not in /metrics"
    return float(m.group(1))


def _stop(client) -> None:
    client.__exit__(None, None, None)


def test_leftovers_of_every_stage_removed_valid_and_live_kept(served_app, tiny_cache, tiny_bundle, tmp_path,
                                                              auth, caplog):
    from app.store import bundle_archive_bytes

    data = tmp_path / "data"
    c = served_app(tiny_cache, data)
    try:  # v1 from the demo, v2 by upload: two valid versions on disk
        r = c.put("/v1/admin/maps/sim-tiny/L1", content=bundle_archive_bytes(tiny_bundle),
                  headers={**auth, "content-type": "application/gzip"})
        assert r.status_code == 200 and r.json()["version"] == 2, r.text
    finally:
        _stop(c)
    level = data / "maps" / "sim-tiny" / "L1"
    assert sorted(p.name for p in level.iterdir()) == ["v1", "v2"]
    big = b"\0" * 4096
    dead = {
        # an upload: spooling, extracted, being copied into managed storage, an old version being removed
        "upload spooling": _plant(data / "tmp" / "upload-k2j4h5g6", {"tmpabc123": big}),
        "upload extracted": _plant(data / "tmp" / "upload-q1w2e3r4", {"x/b/bundle.json": b"{}", "x/b/graph.npz": big}),
        "copy staged": _plant(level / ".v3.stage-a1b2c3", {"bundle.json": b"{}", "field.safetensors": big}),
        "copy legacy": _plant(level / ".v3.z9y8x7w6", {"bundle.json": b"{}"}),
        "old version aside": _plant(level / ".v1.old-d4e5f6", {"graph.npz": big}),
        # a build: demo work dir with a half-simulated capture and a half-written bundle
        "build work": _plant(data / "demo" / ".tiny-seed1.stage-g7h8i9",
                             {"sim/.capture.stage-j1/poses.csv": b"id", "bundles/.L1.stage-k2/graph.npz": big}),
        "build legacy": _plant(data / "demo" / ".tiny-seed2.m3n4o5p6", {"sim/poses.csv": b"id"}),
        "cli build": _plant(data / "bundles" / ".campus-L1.stage-r7s8", {"field.safetensors": big}),
    }
    orphan_v3 = _plant(level / "v3", {"bundle.json": b"{}"})  # swapped in, DB not yet written: kept
    user_files = _plant(data / "bundles" / "campus-L1", {"bundle.json": b"{}"})
    with fsio.staging_dir(level / "v4") as live_copy, fsio.scratch_dir(data / "tmp", "upload-") as live_upload, \
            fsio.staging_dir(data / "demo" / "small-seed0") as live_build:
        (live_upload / "spool").write_bytes(b"in flight")
        (live_build / "sim").mkdir()
        caplog.set_level("WARNING", logger="lamp.store")
        c = served_app(tiny_cache, data)
        try:
            for what, p in dead.items():
                assert not p.exists(), what
            for p in (level / "v1", level / "v2", orphan_v3, user_files, data / "demo" / "tiny-seed0",
                      data / "lamp.db", live_copy, live_upload / "spool", live_build / "sim"):
                assert p.exists(), p
            m = c.get("/metrics").text
            assert _metric(m, "lamp_crash_leftovers_removed_total", '{kind="upload"}') == 2
            assert _metric(m, "lamp_crash_leftovers_removed_total", '{kind="staging"}') == 6
            assert _metric(m, "lamp_crash_leftover_bytes_removed_total") >= 6 * 4096
            logged = " ".join(r.getMessage() for r in caplog.records)
            assert "removed 8 leftover(s)" in logged and "upload-k2j4h5g6" in logged
            # The service is intact: the replaced map (v2) answers.
            assert c.get("/readyz").status_code == 200
            sites = c.get("/v1/sites/sim-tiny").json()
            assert sites["levels"][0]["bundle_version"] == 2 and sites["levels"][0]["loaded"]
        finally:
            _stop(c)


@pytest.mark.slow
def test_kill_9_during_an_upload_then_restart(tiny_cache, tiny_bundle, tmp_path):
    """A real server killed with SIGKILL while an upload streams in: its scratch dir survives the
    crash; the restarted server removes it, counts it, and serves the map unchanged."""
    from app.store import bundle_archive_bytes
    from tests.app.conftest import seed_data_dir
    from serving import free_port, serve, stop, wait_ready

    data = seed_data_dir(tiny_cache, tmp_path / "data")
    port = free_port()
    env = dict(data_dir=data, demo_preset="tiny", viewer="0", admin_keys="k" * 24, torch_threads=1)
    proc = serve(port, data.parent, **env)
    try:
        wait_ready(proc, port)
        archive = bundle_archive_bytes(tiny_bundle)
        head = (f"PUT /v1/admin/maps/sim-tiny/L1 HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {'k' * 24}"
                f"\r\nContent-Type: application/gzip\r\nContent-Length: {len(archive) + (1 << 20)}\r\n\r\n")
        sock = socket.create_connection(("127.0.0.1", port))
        sock.sendall(head.encode() + archive[: len(archive) // 2])
        deadline = time.monotonic() + 20
        while not list((data / "tmp").glob("upload-*")) and time.monotonic() < deadline:
            time.sleep(0.05)
        uploads = list((data / "tmp").glob("upload-*"))
        assert len(uploads) == 1 and fsio.in_use(uploads[0])
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        sock.close()
        assert uploads[0].exists() and not fsio.in_use(uploads[0])  # the crash left it behind
        proc = serve(port, data.parent, **env)
        wait_ready(proc, port)
        assert not uploads[0].exists() and list((data / "tmp").iterdir()) == []
        m = httpx.get(f"http://127.0.0.1:{port}/metrics").text
        assert _metric(m, "lamp_crash_leftovers_removed_total", '{kind="upload"}') == 1
        site = httpx.get(f"http://127.0.0.1:{port}/v1/sites/sim-tiny").json()
        assert site["levels"][0]["bundle_version"] == 1 and site["levels"][0]["loaded"]
    finally:
        stop(proc)
