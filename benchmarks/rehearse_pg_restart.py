"""Rehearsal: PostgreSQL stopped for a while under load, with two replicas on it (issue 26).

Two ``lamp serve`` replicas on a throwaway PostgreSQL (``scripts/pg.sh``), loopback only, the
``tiny`` demo site. Closed-loop clients query both replicas; a writer replaces the map through
A and B in turn (``PUT /v1/admin/maps/...``). After ``--before`` seconds the server is stopped
(``pg.sh pause``: a fast shutdown, every connection cut) for ``--outage`` seconds, then started
again on the same data; the load runs ``--after`` seconds more. Then one more replace through A
must succeed and reach B, and the database and both replicas must agree on the served version.

Reported, per phase (before / during / after the outage): queries by HTTP status, admin writes
by status and problem code (and whether each 503 carried ``Retry-After``); whether each replica's
versions only moved forward; whether every acknowledged version is in the database and the head
row, its level row, its files and both replicas agree (nothing lost or torn).

    python benchmarks/rehearse_pg_restart.py --label after      # ~2 minutes on 2 busy cores

Writes ``benchmarks/results/rehearsal_pg_restart_<label>.{json,md}``.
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
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.replicas import Replica  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_replicas import variant  # noqa: E402

KEY = "rehearsal-admin-key-0123456789"
SITE, LEVEL = "sim-tiny", "L1"
TEXTS = ["a bench", "a parked car", "a tree", "a red fire hydrant", "a trash can", "a bus stop"]
PHASES = ("before", "during", "after")


def pg(cmd: str, pg_dir: Path) -> str:
    r = subprocess.run(["bash", str(ROOT / "scripts" / "pg.sh"), cmd, str(pg_dir)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"scripts/pg.sh {cmd} failed: {r.stderr.strip()}")
    return r.stdout.strip()


class Clock:
    """Which phase a moment belongs to (the outage's start and end are set as they happen)."""

    def __init__(self) -> None:
        self.down_at: float | None = None
        self.up_at: float | None = None

    def phase(self, t: float) -> str:
        if self.down_at is None or t < self.down_at:
            return "before"
        return "during" if self.up_at is None or t < self.up_at else "after"


def call(fn, *args, **kw) -> tuple[object, object, dict]:
    """``(status, body, headers)``; a transport error is its repr as the status."""
    try:
        status, body = fn(*args, **kw)
        return status, body, {}
    except OSError as e:
        return repr(e), None, {}


def request(rep: Replica, method: str, path: str, data: bytes | None,
            ctype: str = "application/json") -> tuple[object, dict, Any]:
    """One admin request: ``(status, JSON body or {}, response headers)``; a transport error is its
    repr as the status."""
    import urllib.error
    import urllib.request

    req = urllib.request.Request(rep.base + path, data=data, method=method,
                                 headers={"Content-Type": ctype, "Authorization": f"Bearer {KEY}"})
    try:
        with urllib.request.urlopen(req, timeout=120) as resp:
            body, status, headers = resp.read(), resp.status, resp.headers  # case-insensitive .get
    except urllib.error.HTTPError as e:
        body, status, headers = e.read(), e.code, e.headers
    except OSError as e:
        return repr(e), {}, {}
    try:
        parsed = json.loads(body or b"null")
    except json.JSONDecodeError:
        parsed = None
    return status, parsed if isinstance(parsed, dict) else {}, headers


def put(rep: Replica, path: Path) -> tuple[object, dict, str | None]:
    """One replace through ``rep``: ``(status, body, Retry-After header)``."""
    status, body, headers = request(rep, "PUT", f"/v1/admin/maps/{SITE}/{LEVEL}",
                                    json.dumps({"path": str(path)}).encode())
    return status, body, headers.get("Retry-After")


def run(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lamp-rehearse-pg-"))
    pg_dir = Path(tempfile.gettempdir()) / f"{work.name}-pg"  # the server's user must reach it
    url = pg("start", pg_dir).split("=", 1)[1]
    env = {"LAMP_DEMO_PRESET": "tiny", "LAMP_ADMIN_KEYS": KEY, "LAMP_SYNC_INTERVAL_S": str(args.sync_interval),
           "LAMP_LOG_LEVEL": "warning"}
    reps = [Replica(n, work / n, url, env=dict(env)) for n in ("a", "b")]
    cache = args.demo_cache
    if cache is not None and (cache / "tiny-seed0" / "demo.json").is_file():
        for r in reps:
            shutil.copytree(cache / "tiny-seed0", r.data_dir / "demo" / "tiny-seed0")
    try:
        t0 = time.monotonic()
        for r in reps:
            r.start()
        for r in reps:
            r.wait_ready(args.ready_timeout)
        ready_s = round(time.monotonic() - t0, 1)
        a, b = reps
        builder = next(r for r in reps if (r.data_dir / "demo" / "tiny-seed0" / "demo.json").is_file())
        demo_dir = builder.data_dir / "demo" / "tiny-seed0"
        if cache is not None and not (cache / "tiny-seed0").exists():
            shutil.copytree(demo_dir, cache / "tiny-seed0")
        demo = json.loads((demo_dir / "demo.json").read_text())
        src = demo_dir / demo["bundles"][0]
        n_variants = 64
        variants = {r.name: [variant(src, r.data_dir / "in" / f"v{i}", f"{r.name}{i}") for i in range(n_variants)]
                    for r in reps}
        body = demo["example"]

        clock = Clock()
        queries: list[tuple] = []  # (replica, t_start, t_end, status, map_version, code)
        writes: list[tuple] = []  # (replica, t_start, t_end, status, version, code, retry_after)
        stop = threading.Event()

        def client(rep: Replica, i: int) -> None:
            j = 0
            while not stop.is_set():
                q = {**body, "goal": {"text": TEXTS[(i + j) % len(TEXTS)]}, "options": {"top_k": 3}}
                ts = time.monotonic()
                status, d, _ = call(rep.post, "/v1/query", q, timeout=60)
                d = d if isinstance(d, dict) else {}
                queries.append((rep.name, ts, time.monotonic(), status, d.get("map_version"), d.get("code")))
                j += 1

        def writer() -> None:
            k = 0
            while not stop.is_set() and k < n_variants * 2:
                rep = reps[k % 2]
                ts = time.monotonic()
                status, d, retry = put(rep, variants[rep.name][k // 2])
                d = d if isinstance(d, dict) else {}
                writes.append((rep.name, ts, time.monotonic(), status, d.get("version"), d.get("code"), retry))
                k += 1
                stop.wait(args.write_pause)

        threads = [threading.Thread(target=client, args=(reps[i % 2], i), daemon=True) for i in range(args.clients)]
        threads.append(threading.Thread(target=writer, daemon=True))
        t_start = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(args.before)
        clock.down_at = time.monotonic()
        pg("pause", pg_dir)
        stopped_s = time.monotonic() - clock.down_at
        time.sleep(max(0.0, args.outage - stopped_s))
        pg("resume", pg_dir)
        clock.up_at = time.monotonic()
        time.sleep(args.after)
        stop.set()
        for t in threads:
            t.join(180)
        t_end = time.monotonic()

        # Recovery without a restart: one more replace through A reaches B.
        t_final = time.monotonic()
        status, final, _ = put(a, variant(src, a.data_dir / "in" / "final", "final"))
        final_version = final.get("version") if isinstance(final, dict) else None
        reached = {}
        for r in reps:
            deadline = time.monotonic() + args.recover_timeout
            while time.monotonic() < deadline:
                served = {(m["site_id"], m["level_name"]): m for m in (r.get("/healthz")[1] or {}).get("maps", [])}
                if served.get((SITE, LEVEL), {}).get("version") == final_version:
                    reached[r.name] = round(time.monotonic() - t_final, 2)
                    break
                time.sleep(0.2)
        consistency = check_database(url, reps, writes, final_version)
        pids_alive = {r.name: r.proc is not None and r.proc.poll() is None for r in reps}
        return {
            "rehearsal": "pg_restart", "label": args.label, "git": args.code or git_rev(), "replicas": 2,
            "clients": args.clients, "outage_s": round(clock.up_at - clock.down_at, 2),
            "phases_s": {"before": round(clock.down_at - t_start, 1), "during": round(clock.up_at - clock.down_at, 1),
                         "after": round(t_end - clock.up_at, 1)},
            "sync_interval_s": args.sync_interval, "ready_s": ready_s,
            "queries": summarise_queries(queries, clock, reps),
            "writes": summarise_writes(writes, clock),
            "final_replace": {"status": status, "version": final_version, "served_after_s": reached},
            "replicas_alive_without_restart": pids_alive,
            "consistency": consistency,
            "machine": {"cpus": os.cpu_count(), "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
                        "python": platform.python_version()},
        }
    finally:
        for r in reps:
            r.stop()
        pg("stop", pg_dir)
        if args.keep_logs:
            for r in reps:
                if r.log_path.is_file():
                    shutil.copy(r.log_path, args.keep_logs / f"{args.label}-{r.name}.log")
        shutil.rmtree(work, ignore_errors=True)


def summarise_queries(rows: list[tuple], clock: Clock, reps: list[Replica]) -> dict:
    out: dict = {}
    for ph in PHASES:
        mine = [r for r in rows if clock.phase(r[1]) == ph]
        lat = sorted((r[2] - r[1]) * 1e3 for r in mine if r[3] == 200)
        out[ph] = {"total": len(mine), "by_status": dict(Counter(str(r[3]) for r in mine)),
                   "codes": dict(Counter(r[5] for r in mine if r[5] is not None)),
                   "latency_ms_200": {"p50": percentile(lat, 0.5), "p99": percentile(lat, 0.99),
                                      "max": percentile(lat, 1.0)}}
    out["http_500"] = sum(1 for r in rows if r[3] == 500)
    out["non_200"] = sum(1 for r in rows if r[3] != 200)
    out["monotonic"] = {}
    for rep in reps:
        vs = [r[4] for r in sorted(rows, key=lambda r: r[2]) if r[0] == rep.name and r[3] == 200]
        out["monotonic"][rep.name] = vs == sorted(vs)
    return out


def percentile(xs: list[float], q: float) -> float | None:
    """Nearest-rank percentile of sorted ``xs`` (None when empty), 0.1 ms."""
    return round(xs[min(len(xs) - 1, int(q * len(xs)))], 1) if xs else None


def summarise_writes(rows: list[tuple], clock: Clock) -> dict:
    out: dict = {}
    for ph in PHASES:
        mine = [r for r in rows if clock.phase(r[1]) == ph]
        s503 = [r for r in mine if r[3] == 503]
        out[ph] = {"total": len(mine), "by_status": dict(Counter(str(r[3]) for r in mine)),
                   "codes": dict(Counter(r[5] for r in mine if r[5] is not None)),
                   "503_with_retry_after": sum(1 for r in s503 if r[6])}
    out["acknowledged_versions"] = [r[4] for r in rows if r[3] == 200]
    return out


def check_database(url: str, reps: list[Replica], writes: list[tuple], final_version) -> dict:
    """The head row, the level row, its files and both replicas agree; no acknowledged version is
    newer than the head (lost) and versions handed out never repeat."""
    from sqlalchemy import create_engine, text

    eng = create_engine(url)
    try:
        with eng.connect() as c:
            head = c.execute(text("SELECT version, sha256 FROM map_heads WHERE site_id = :s AND level_name = :l"),
                             {"s": SITE, "l": LEVEL}).one()
            level = c.execute(text("SELECT l.id, l.version, l.sha256 FROM levels l JOIN sites s ON s.id = l.site_pk "
                                   "WHERE s.site_id = :s AND l.level_name = :l"), {"s": SITE, "l": LEVEL}).one()
            files = c.execute(text("SELECT count(*), count(b.sha256) FROM level_files f LEFT JOIN blobs b "
                                   "ON b.sha256 = f.sha256 WHERE f.level_pk = :p"), {"p": level.id}).one()
    finally:
        eng.dispose()
    acked = [r[4] for r in writes if r[3] == 200] + ([final_version] if final_version is not None else [])
    served = {}
    for r in reps:
        maps = (r.get("/healthz")[1] or {}).get("maps", [])
        served[r.name] = next(({"version": m["version"], "sha256": m["sha256"]} for m in maps
                               if (m["site_id"], m["level_name"]) == (SITE, LEVEL)), None)
    ok = (head.version == level.version == final_version and head.sha256 == level.sha256
          and files[0] > 0 and files[0] == files[1] and len(set(acked)) == len(acked)
          and all(v <= head.version for v in acked)
          and all(s == {"version": head.version, "sha256": head.sha256} for s in served.values()))
    return {"ok": ok, "head_version": head.version, "level_version": level.version,
            "head_sha_matches_level": head.sha256 == level.sha256, "files": files[0], "files_with_blob": files[1],
            "acknowledged": len(acked), "acknowledged_unique": len(set(acked)), "served": served}


def git_rev() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def markdown(res: dict) -> str:
    q, w, c = res["queries"], res["writes"], res["consistency"]
    fr = res["final_replace"]
    lines = [
        f"# Rehearsal: PostgreSQL stopped {res['outage_s']} s under load, two replicas ({res['label']})",
        "",
        f"Code: {res['git']}. Loopback; tiny demo site (simulated sensor); "
        f"{res['clients']} closed-loop query clients split over replicas A and B, one writer replacing the map "
        f"through A and B in turn. Phases: {res['phases_s']['before']} s before, {res['phases_s']['during']} s "
        f"with the server stopped (`scripts/pg.sh pause`: fast shutdown), {res['phases_s']['after']} s after. "
        f"Sync poll every {res['sync_interval_s']} s. {res['machine']['cpus']} CPUs shared with other work "
        f"(load average at the end {res['machine']['loadavg_at_end']}).",
        "",
        "| phase | queries | query statuses | answered p50 / p99 / max ms | writes | write statuses (codes) "
        "| 503s with Retry-After |",
        "|---|---|---|---|---|---|---|",
    ]
    for ph in PHASES:
        qs, ws = q[ph], w[ph]
        lat = qs["latency_ms_200"]
        lines.append(f"| {ph} | {qs['total']} | {qs['by_status']} | {lat['p50']} / {lat['p99']} / {lat['max']} "
                     f"| {ws['total']} | {ws['by_status']} {ws['codes'] or ''} | {ws['503_with_retry_after']} |")
    lines += [
        "",
        f"- **HTTP 500 on queries: {q['http_500']}** (any non-200: {q['non_200']}; codes during the outage: "
        f"{q['during']['codes'] or 'none'}).",
        f"- Versions only moved forward on each replica: {q['monotonic']}.",
        f"- Recovery without a restart (same processes: {res['replicas_alive_without_restart']}): a replace "
        f"through A after the outage answered {fr['status']} (version {fr['version']}); served by "
        f"{fr['served_after_s']} s after it was sent.",
        f"- Nothing lost or torn: {'yes' if c['ok'] else 'NO'} — head v{c['head_version']} = level row "
        f"v{c['level_version']} (same digest: {c['head_sha_matches_level']}), {c['files_with_blob']}/{c['files']} "
        f"files with their blob, {c['acknowledged']} acknowledged versions all distinct "
        f"({c['acknowledged_unique']}) and none newer than the head; replicas serve {c['served']}.",
    ]
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="PostgreSQL stopped under load with two replicas (issue 26).")
    p.add_argument("--label", default="after", help="results file suffix (e.g. before / after)")
    p.add_argument("--before", type=float, default=15.0)
    p.add_argument("--outage", type=float, default=10.0)
    p.add_argument("--after", type=float, default=20.0)
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--write-pause", type=float, default=0.5, help="seconds between two replaces")
    p.add_argument("--sync-interval", type=float, default=2.0)
    p.add_argument("--ready-timeout", type=float, default=900.0)
    p.add_argument("--recover-timeout", type=float, default=60.0)
    add_common_args(p)
    return p.parse_args(argv)


def add_common_args(p: argparse.ArgumentParser) -> None:
    """Options every rehearsal takes."""
    p.add_argument("--demo-cache", type=Path, help="a built tiny demo (<dir>/tiny-seed0): reused, or kept there")
    p.add_argument("--code", help="what code ran, for the report (default: git HEAD of this tree)")
    p.add_argument("--keep-logs", type=Path, help="copy the servers' logs into this directory")
    p.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")


def write_results(args: argparse.Namespace, name: str, res: dict, md: str) -> None:
    """``<out-dir>/rehearsal_<name>_<label>.{json,md}``, and the markdown on stdout."""
    base = args.out_dir / f"rehearsal_{name}_{args.label}"
    base.parent.mkdir(parents=True, exist_ok=True)
    for suffix, body in ((".json", json.dumps(res, indent=2) + "\n"), (".md", md)):
        base.with_suffix(suffix).write_text(body)
    print(md)


# ---------------------------------------------------------------------- rehearsals on one lamp serve
def add_server_args(p: argparse.ArgumentParser, port: int, workers: int | None = 1) -> None:
    """Options of a rehearsal on one ``lamp serve`` (``rehearse_slow_clients.start_server``), and the
    common ones: ``--label``, ``--port``, ``--workers`` (``LAMP_WORKERS``; 0: ``lamp serve``'s default),
    ``--env``, ``--server-root``, ``--ready-timeout``."""
    p.add_argument("--label", default="after")
    p.add_argument("--port", type=int, default=port)
    p.add_argument("--workers", type=int, default=workers or 0,
                   help="worker processes (LAMP_WORKERS); 0: lamp serve's default (one per core)")
    p.add_argument("--env", action="append", default=[], help="KEY=VALUE for the server (repeatable)")
    p.add_argument("--server-root", type=Path, default=ROOT, help="checkout the server runs from")
    p.add_argument("--ready-timeout", type=float, default=900.0)
    add_common_args(p)


def server_line(res: dict) -> str:
    """The report's first sentence: the code, the server's checkout and its extra environment."""
    return (f"Code: `{res['git']}` (server from `{res['server_root']}`); extra env: "
            f"`{' '.join(res['env']) or 'none'}`.")


def stop_server(rep: Replica | None, args: argparse.Namespace, tag: str, work: Path, *events: threading.Event) -> None:
    """The end of a rehearsal on one server: set ``events`` (its clients stop), stop the server, keep
    its log as ``<keep-logs>/<tag>-<label>.log`` when asked, remove the work directory."""
    for e in events:
        e.set()
    if rep is not None:
        rep.stop()
        if args.keep_logs and rep.log_path.is_file():
            shutil.copy(rep.log_path, args.keep_logs / f"{tag}-{args.label}.log")
    shutil.rmtree(work, ignore_errors=True)


def result_head(args: argparse.Namespace, name: str) -> dict[str, Any]:
    """The first keys of a rehearsal's result: what ran, from which checkout, with what environment."""
    return {"rehearsal": name, "label": args.label, "git": args.code or git_rev(), "server_root": str(args.server_root),
            "env": [e for e in args.env if not e.startswith("LAMP_ADMIN_KEYS=")]}


def rehearsal_main(name: str, parse, run, markdown, argv: list[str] | None) -> int:
    """Parse, run, write ``rehearsal_<name>_<label>.{json,md}``; exit status 0 when ``passed``."""
    args = parse(argv)
    res = run(args)
    write_results(args, name, res, markdown(res))
    return 0 if res["passed"] else 1


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    res = run(args)
    write_results(args, "pg_restart", res, markdown(res))
    return 0 if res["queries"]["http_500"] == 0 and res["consistency"]["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
