"""Rehearsal 2 of issue 26, short: the data directory on a small tmpfs fills up during an import.
Both a server-path and an uploaded import answer 507 ``INSUFFICIENT_STORAGE`` naming the disk, the
previous version keeps serving, nothing is left behind, and the import succeeds once space is
freed. The full run with committed results is ``benchmarks/rehearse_disk_full.py``."""

from __future__ import annotations

import argparse
import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from app.errors import is_disk_full

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import rehearse_disk_full  # noqa: E402


def test_disk_full_is_recognised_through_the_cause_chain():
    try:
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError as e:
            raise RuntimeError("copy failed") from e
    except RuntimeError as wrapped:
        assert is_disk_full(wrapped)
    assert not is_disk_full(OSError(errno.EACCES, "Permission denied"))


def _can_mount(tmp_path: Path) -> bool:
    if os.geteuid() != 0:
        return False
    probe = tmp_path / "probe"
    probe.mkdir()
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(probe)], capture_output=True).returncode == 0
    if ok:
        subprocess.run(["umount", str(probe)], check=False)
    return ok


@pytest.mark.slow
def test_disk_fills_up_during_an_import(tiny_cache, tmp_path):
    if not _can_mount(tmp_path):
        pytest.skip("needs root and mount -t tmpfs")
    args = argparse.Namespace(label="test", size_mb=24, leave_kb=256, seconds=1.5, clients=1, ready_timeout=300.0,
                              demo_cache=tiny_cache / "demo", code=None, keep_logs=None)
    res = rehearse_disk_full.run(args)
    for name, attempt in res["full_disk_imports"].items():
        assert attempt["status"] == 507 and attempt["code"] == "INSUFFICIENT_STORAGE", (name, attempt)
        assert "LAMP_DATA_DIR" in attempt["detail"] and "MiB free" in attempt["detail"], attempt
        assert attempt["leftovers_after"] == [], attempt
    q = res["queries"]
    assert q["full"]["total"] > 0 and q["full"]["by_status"] == {"200": q["full"]["total"]}, q
    assert q["full"]["versions"] == [1]
    assert res["after_freeing"]["status"] == 200 and res["after_freeing"]["version"] == 2
    assert 2 in q["freed"]["versions"] and res["process_alive"]
