"""Rehearsal: the disk fills up during an import (issue 26).

One ``lamp serve`` process (SQLite) whose data directory is a small tmpfs, loopback only, the
``tiny`` demo site. Queries run throughout. The disk is filled (a filler file) until less than
a bundle is free; then the map is replaced twice, once from a bundle directory on the server and
once as an uploaded ``.tar.gz``. Both must fail with a clear problem naming the disk while the
previous version keeps answering, and leave no staging, upload or half-written version behind.
After the filler is deleted the same replace must succeed and be served.

Needs root (``mount -t tmpfs``).

    python benchmarks/rehearse_disk_full.py --label after --demo-cache /tmp/tiny-demo

Writes ``benchmarks/results/rehearsal_disk_full_<label>.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.replicas import Replica  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rehearse_pg_restart  # noqa: E402
from bench_replicas import variant  # noqa: E402
from rehearse_pg_restart import git_rev, request  # noqa: E402

KEY = rehearse_pg_restart.KEY
SITE, LEVEL = "sim-tiny", "L1"


def leftovers(data: Path) -> list[str]:
    """Staging / swapped-out directories, upload scratch dirs and map versions beyond the first."""
    from lamp_core.fsio import LEFTOVER_RE

    found = [str(p.relative_to(data)) for p in data.rglob(".*") if LEFTOVER_RE.match(p.name)]
    found += [str(p.relative_to(data)) for p in (data / "tmp").glob("*")] if (data / "tmp").is_dir() else []
    found += [str(p.relative_to(data)) for p in (data / "maps" / SITE / LEVEL).glob("v*") if p.name != "v1"]
    return sorted(found)


def fill(disk: Path, leave: int) -> Path:
    """A filler file that leaves about ``leave`` bytes free on ``disk``."""
    filler = disk / "filler"
    free = shutil.disk_usage(disk).free
    with open(filler, "wb") as f:
        block = b"\0" * (1 << 20)
        todo = max(0, free - leave)
        while todo > 0:
            n = min(len(block), todo)
            f.write(block[:n])
            todo -= n
    return filler


def run(args) -> dict:
    from app.store import bundle_archive_bytes

    work = Path(tempfile.mkdtemp(prefix="lamp-rehearse-disk-"))
    disk = work / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={args.size_mb}m", "tmpfs", str(disk)], check=True)
    rep = Replica("a", disk, f"sqlite:///{disk}/lamp.db",
                  env={"LAMP_DEMO_PRESET": "tiny", "LAMP_ADMIN_KEYS": KEY, "LAMP_LOG_LEVEL": "warning"})
    if args.demo_cache is not None and (args.demo_cache / "tiny-seed0" / "demo.json").is_file():
        shutil.copytree(args.demo_cache / "tiny-seed0", disk / "demo" / "tiny-seed0")
    queries: list[tuple] = []  # (t, phase, status, map_version)
    phase = ["before"]
    stop = threading.Event()
    try:
        rep.start()
        rep.wait_ready(args.ready_timeout)
        demo = json.loads((disk / "demo" / "tiny-seed0" / "demo.json").read_text())
        src = disk / "demo" / "tiny-seed0" / demo["bundles"][0]
        v2 = variant(src, disk / "in" / "v2", "v2")
        archive = bundle_archive_bytes(v2)  # built in memory: uploaded while the disk is full
        bundle_bytes = sum(f.stat().st_size for f in v2.rglob("*") if f.is_file())

        def client() -> None:
            while not stop.is_set():
                try:
                    status, d = rep.post("/v1/query", demo["example"], timeout=60)
                except OSError as e:
                    status, d = repr(e), None
                queries.append((time.monotonic(), phase[0], status, d.get("map_version") if isinstance(d, dict)
                                else None))

        threads = [threading.Thread(target=client, daemon=True) for _ in range(args.clients)]
        for t in threads:
            t.start()
        time.sleep(args.seconds)
        phase[0] = "full"
        filler = fill(disk, args.leave_kb * 1024)
        free_full = shutil.disk_usage(disk).free
        attempts = {}
        for name, data, ctype in (("path", json.dumps({"path": str(v2)}).encode(), "application/json"),
                                  ("upload", archive, "application/gzip")):
            t0 = time.monotonic()
            status, body, _ = request(rep, "PUT", f"/v1/admin/maps/{SITE}/{LEVEL}", data, ctype)
            attempts[name] = {"status": status, "code": body.get("code"), "detail": body.get("detail"),
                              "seconds": round(time.monotonic() - t0, 2), "leftovers_after": leftovers(disk)}
        time.sleep(args.seconds)
        phase[0] = "freed"
        filler.unlink()
        t0 = time.monotonic()
        status, body, _ = request(rep, "PUT", f"/v1/admin/maps/{SITE}/{LEVEL}",
                                  json.dumps({"path": str(v2)}).encode(), "application/json")
        retry = {"status": status, "version": body.get("version"), "seconds": round(time.monotonic() - t0, 2)}
        time.sleep(args.seconds)
        stop.set()
        for t in threads:
            t.join(60)
        alive = rep.proc is not None and rep.proc.poll() is None
    finally:
        stop.set()
        rep.stop()
        if args.keep_logs and rep.log_path.is_file():
            shutil.copy(rep.log_path, args.keep_logs / f"disk-{args.label}.log")
        subprocess.run(["umount", str(disk)], check=False)
        shutil.rmtree(work, ignore_errors=True)
    by_phase = {}
    for ph in ("before", "full", "freed"):
        rows = [q for q in queries if q[1] == ph]
        by_phase[ph] = {"total": len(rows), "by_status": dict(Counter(str(q[2]) for q in rows)),
                        "versions": sorted({q[3] for q in rows if q[3] is not None})}
    return {"rehearsal": "disk_full", "label": args.label, "git": args.code or git_rev(), "tmpfs_mb": args.size_mb,
            "bundle_bytes": bundle_bytes, "free_bytes_when_full": free_full, "clients": args.clients,
            "queries": by_phase, "full_disk_imports": attempts, "after_freeing": retry,
            "process_alive": alive, "machine": {"cpus": os.cpu_count(),
                                                "loadavg_at_end": [round(x, 2) for x in os.getloadavg()]}}


def markdown(res: dict) -> str:
    q, att, retry = res["queries"], res["full_disk_imports"], res["after_freeing"]
    lines = [
        f"# Rehearsal: the disk fills up during an import ({res['label']})",
        "",
        f"Code: {res['git']}. One `lamp serve` (SQLite) with its data directory on a {res['tmpfs_mb']} MB tmpfs, "
        f"tiny demo site (simulated sensor), {res['clients']} query clients throughout. The disk was filled "
        f"until {res['free_bytes_when_full'] / 1024:.0f} KiB were free (the bundle: "
        f"{res['bundle_bytes'] / 1024:.0f} KiB), then the map was replaced from a server path and as an "
        f"uploaded .tar.gz; then the filler was deleted and the replace sent again.",
        "",
        *table(["replace while full", "status", "code", "leftovers after it"],
               [[n, a["status"], a["code"], a["leftovers_after"] or "none"] for n, a in att.items()]),
        "",
        f"Detail (path): {att['path']['detail']!r}",
        "",
        *table(["phase", "queries", "statuses", "map versions answered"],
               [[ph, r["total"], r["by_status"], r["versions"]] for ph, r in q.items()]),
    ]
    lines += [
        "",
        f"- After the filler was deleted the replace answered {retry['status']} (version {retry['version']}, "
        f"{retry['seconds']} s); the process was never restarted (alive at the end: {res['process_alive']}).",
    ]
    return "\n".join(lines) + "\n"


def table(header: list[str], rows: list[list]) -> list[str]:
    """Markdown table lines."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="The disk fills up during an import (issue 26).")
    p.add_argument("--label", default="after")
    p.add_argument("--size-mb", type=int, default=24, help="tmpfs size for the data directory")
    p.add_argument("--leave-kb", type=int, default=256, help="free space left by the filler")
    p.add_argument("--seconds", type=float, default=5.0, help="length of each phase")
    p.add_argument("--clients", type=int, default=2)
    p.add_argument("--ready-timeout", type=float, default=600.0)
    rehearse_pg_restart.add_common_args(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    res = run(args)
    rehearse_pg_restart.write_results(args, "disk_full", res, markdown(res))
    ok = all(a["status"] == 507 and not a["leftovers_after"] for a in res["full_disk_imports"].values())
    return 0 if ok and res["after_freeing"]["status"] == 200 else 1


if __name__ == "__main__":
    raise SystemExit(main())
