"""Multi-replica benchmark: two ``lamp serve`` replicas on one PostgreSQL, on loopback.

Both replicas start together on an empty database with the ``tiny`` demo configured: one
builds and imports it (advisory lock), the other waits and loads it from the database.
Closed-loop clients are split evenly between the replicas; partway through, the map is
replaced through replica A. Reported: per-replica queries/s (before and after the swap),
latency percentiles, failed queries, and how long after A's PUT returned replica B first
answered with the new ``map_version``.

    python benchmarks/bench_replicas.py                       # starts a throwaway PostgreSQL
    python benchmarks/bench_replicas.py --database-url postgresql+psycopg://...

Writes ``benchmarks/results/replicas_tiny.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.replicas import Replica  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import percentile as _percentile  # noqa: E402

KEY = "bench-admin-key-0123456789"
TEXTS = ["a bench", "a parked car", "a tree", "a red fire hydrant", "a trash can", "a bus stop"]


def start_postgres(pg_dir: Path) -> str:
    """A throwaway server (scripts/pg.sh) in ``pg_dir``; returns its URL."""
    r = subprocess.run(["bash", str(ROOT / "scripts" / "pg.sh"), "start", str(pg_dir)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"scripts/pg.sh start failed: {r.stderr.strip()}")
    return r.stdout.strip().split("=", 1)[1]


def variant(src: Path, dst: Path, note: str) -> Path:
    """A copy of bundle ``src`` whose bundle.json differs (so the import is a new map version)."""
    shutil.copytree(src, dst)
    meta = json.loads((dst / "bundle.json").read_text())
    meta.update(map_id=f"{note:0>32}"[:32], note=note)
    (dst / "bundle.json").write_text(json.dumps(meta, indent=1))
    return dst


def percentile(xs: list[float], q: float) -> float | None:
    """``bench_service.percentile`` rounded to 0.01 ms; None for no samples."""
    return round(_percentile(xs, q), 2) if xs else None


def client(rep: Replica, body: dict, i: int, stop: threading.Event, out: list) -> None:
    j = 0
    while not stop.is_set():
        q = {**body, "goal": {"text": TEXTS[(i + j) % len(TEXTS)]}, "options": {"top_k": 3}}
        t0 = time.monotonic()
        try:
            status, d = rep.post("/v1/query", q, timeout=60)
            version = d.get("map_version") if isinstance(d, dict) else None
        except OSError as e:
            status, version = repr(e), None
        out.append((rep.name, t0, time.monotonic(), status, version))
        j += 1


def summarise(name: str, rows: list, t_start: float, t_swap: float, t_end: float) -> dict:
    mine = [r for r in rows if r[0] == name]
    ok = [r for r in mine if r[3] == 200]
    before = [r for r in ok if r[2] <= t_swap]
    after = [r for r in ok if r[1] >= t_swap]
    lat = [(r[2] - r[1]) * 1e3 for r in ok]
    versions = [r[4] for r in sorted(ok, key=lambda r: r[2])]
    return {"queries": len(mine), "failed": len(mine) - len(ok),
            "qps": round(len(ok) / (t_end - t_start), 2),
            "qps_before_swap": round(len(before) / max(t_swap - t_start, 1e-9), 2),
            "qps_after_swap": round(len(after) / max(t_end - t_swap, 1e-9), 2),
            "latency_ms": {"p50": percentile(lat, 0.5), "p95": percentile(lat, 0.95), "max": percentile(lat, 1.0)},
            "versions_seen": sorted({v for v in versions if v is not None}),
            "monotonic": versions == sorted(versions)}


def run(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lamp-bench-replicas-"))
    pg_dir = Path(tempfile.gettempdir()) / f"{work.name}-pg"  # not inside ``work``: the server's user must reach it
    pg_started = args.database_url is None
    url = args.database_url or start_postgres(pg_dir)
    env = {"LAMP_DEMO_PRESET": "tiny", "LAMP_ADMIN_KEYS": KEY, "LAMP_SYNC_INTERVAL_S": str(args.sync_interval),
           "LAMP_LOG_LEVEL": "warning"}
    reps = [Replica(n, work / n, url, env=dict(env)) for n in ("a", "b")]
    try:
        t0 = time.monotonic()
        for r in reps:
            r.start()
        ready = {}
        for r in reps:
            r.wait_ready(args.ready_timeout)
            ready[r.name] = round(time.monotonic() - t0, 1)
        a, b = reps
        builder = next(r for r in reps if (r.data_dir / "demo" / "tiny-seed0" / "demo.json").is_file())
        demo = json.loads((builder.data_dir / "demo" / "tiny-seed0" / "demo.json").read_text())
        body = demo["example"]
        src = variant(builder.data_dir / "demo" / "tiny-seed0" / demo["bundles"][0], a.data_dir / "in" / "v2", "v2")

        rows: list = []
        stop = threading.Event()
        threads = [threading.Thread(target=client, args=(reps[i % 2], body, i, stop, rows), daemon=True)
                   for i in range(args.clients)]
        t_start = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(args.seconds * args.swap_at)
        t_swap = time.monotonic()
        status, put = a.put("/v1/admin/maps/sim-tiny/L1", {"path": str(src)},
                            headers={"Authorization": f"Bearer {KEY}"}, timeout=300)
        t_put = time.monotonic()
        if status != 200:
            raise RuntimeError(f"PUT through A failed: {status} {put}")
        time.sleep(max(0.0, args.seconds - (t_put - t_start)))
        stop.set()
        for t in threads:
            t.join(120)
        t_end = time.monotonic()

        def first_new(name: str) -> float | None:
            ts = [r[2] for r in rows if r[0] == name and r[3] == 200 and r[4] == put["version"]]
            return round(min(ts) - t_put, 3) if ts else None

        health_b = b.get("/healthz")[1]
        return {
            "benchmark": "replicas", "preset": "tiny", "replicas": 2, "clients": args.clients,
            "clients_per_replica": {r.name: sum(1 for i in range(args.clients) if i % 2 == k)
                                    for k, r in enumerate(reps)},
            "seconds": round(t_end - t_start, 1), "sync_interval_s": args.sync_interval,
            "sync_mode_b": health_b["sync"]["mode"], "notifications_b": health_b["sync"]["notifications"],
            "ready_s": ready, "demo_built_by": builder.name,
            "swap": {"through": "a", "at_s": round(t_swap - t_start, 2), "put_s": round(t_put - t_swap, 3),
                     "new_version": put["version"],
                     "b_serves_new_after_put_s": first_new("b"), "a_serves_new_after_put_s": first_new("a"),
                     "b_serves_new_after_put_start_s": (None if first_new("b") is None
                                                        else round(first_new("b") + (t_put - t_swap), 3))},
            "per_replica": {r.name: summarise(r.name, rows, t_start, t_swap, t_end) for r in reps},
            "total_qps": round(sum(1 for r in rows if r[3] == 200) / (t_end - t_start), 2),
            "machine": {"cpus": os.cpu_count(), "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
                        "python": platform.python_version(), "database": "PostgreSQL (scripts/pg.sh)"
                        if pg_started else "given URL"},
        }
    finally:
        for r in reps:
            r.stop()
        if pg_started:
            subprocess.run(["bash", str(ROOT / "scripts" / "pg.sh"), "stop", str(pg_dir)], check=False)
        shutil.rmtree(work, ignore_errors=True)


def markdown(res: dict) -> str:
    sw = res["swap"]
    lines = [
        "# Two replicas on one PostgreSQL (tiny demo site, simulated sensor)",
        "",
        f"Loopback only; {res['clients']} closed-loop clients split evenly "
        f"({', '.join(f'{k}: {v}' for k, v in res['clients_per_replica'].items())}); {res['seconds']} s; "
        f"map replaced through replica A at {sw['at_s']} s. Sync: {res['sync_mode_b']}, poll every "
        f"{res['sync_interval_s']} s. Machine: {res['machine']['cpus']} CPUs shared with other work "
        f"(load average at the end {res['machine']['loadavg_at_end']}), 1 torch thread per replica.",
        "",
        "| replica | queries | failed | q/s | q/s before swap | q/s after swap | p50 ms | p95 ms | versions seen "
        "| never older |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in res["per_replica"].items():
        lines.append(f"| {name} | {r['queries']} | {r['failed']} | {r['qps']} | {r['qps_before_swap']} | "
                     f"{r['qps_after_swap']} | {r['latency_ms']['p50']} | {r['latency_ms']['p95']} | "
                     f"{r['versions_seen']} | {'yes' if r['monotonic'] else 'NO'} |")
    lines += [
        "",
        f"- Total: {res['total_qps']} q/s.",
        f"- PUT through A (copy, verify, load, write rows and blobs, commit): {sw['put_s']} s.",
        f"- Replica B first answered with version {sw['new_version']} **{sw['b_serves_new_after_put_s']} s** after "
        f"A's PUT returned ({sw['b_serves_new_after_put_start_s']} s after it was sent); B received "
        f"{res['notifications_b']} notification(s).",
        f"- Start-up: both replicas started together on an empty database; replica {res['demo_built_by']} built "
        f"and imported the demo, the other waited for the lock and loaded it from the database "
        f"(ready after {', '.join(f'{k} {v} s' for k, v in res['ready_s'].items())}, the demo build included).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--database-url", help="an empty PostgreSQL database (default: start a throwaway one)")
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--swap-at", type=float, default=0.5, help="fraction of the run at which A replaces the map")
    p.add_argument("--sync-interval", type=float, default=2.0)
    p.add_argument("--ready-timeout", type=float, default=900.0)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "replicas_tiny")
    args = p.parse_args(argv)
    res = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    md = markdown(res)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
