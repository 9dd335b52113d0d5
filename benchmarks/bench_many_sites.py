"""Many sites under a memory budget: one bundle registered under ``--sites`` site ids, served by
one ``lamp serve`` process under ``LAMP_MAP_MEMORY_MB``, queried on random sites.

Starts ``python -m app serve`` on 127.0.0.1 (no demo, no viewer, one worker: the budget is per
process), imports the bundle under ``site-00`` .. ``site-NN`` through the admin API (each import
loads the level, so the budget evicts as it goes), then

1. **sequential phase**: ``--queries`` goal queries, one at a time, each on a site drawn at random
   (seeded); before each, ``/healthz`` says whether that site's level is resident, so each query is
   classed *warm* (resident) or *cold* (evicted: loaded within the request, or ``503 MAP_LOADING``);
2. **concurrent phase**: ``--clients`` clients for ``--seconds`` on random sites, counting answers
   by status (no errors expected: a cold level loads within ``LAMP_MAP_LOAD_WAIT_S``).

The server's RSS is sampled every 0.2 s throughout; reported against the budget plus the
process's *base*: its RSS after the first query on the first site (encoder loaded, one level
resident) less that level's counted arrays (its bytes less ``LAMP_MAP_LEVEL_OVERHEAD_MB``). Writes ``benchmarks/results/many_sites_<name>.json``
and ``.md``.

    python benchmarks/bench_many_sites.py --bundle B --truth T --sites 50 --budget-mb 512
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import ADMIN_KEY, stop_server, percentile, wait_ready  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class RssSampler(threading.Thread):
    def __init__(self, pid: int, every: float = 0.2) -> None:
        super().__init__(daemon=True)
        self.pid, self.every = pid, every
        self.samples: list[tuple[float, float]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            self.samples.append((time.monotonic() - t0, rss_mb(self.pid)))
            self.stop.wait(self.every)

    def max_since(self, t: float) -> float:
        return max([r for (s, r) in self.samples if s >= t] or [0.0])


def stats(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    return {"n": len(xs), "p50": round(percentile(xs, 0.5), 1), "p90": round(percentile(xs, 0.9), 1),
            "max": round(max(xs), 1), "mean": round(statistics.fmean(xs), 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--truth", type=Path, required=True, help="the simulator's truth.json (texts, starts)")
    ap.add_argument("--sites", type=int, default=50)
    ap.add_argument("--budget-mb", type=int, default=512)
    ap.add_argument("--load-wait-s", type=float, default=None, help="LAMP_MAP_LOAD_WAIT_S (default: the service's)")
    ap.add_argument("--level-overhead-mb", type=float, default=None,
                    help="LAMP_MAP_LEVEL_OVERHEAD_MB (default: the service's); 0 measures what levels cost beyond their count")
    ap.add_argument("--malloc-arena-max", type=int, default=None, help="MALLOC_ARENA_MAX for the server (the image sets 2)")
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--port", type=int, default=8725)
    ap.add_argument("--name", default="campus")
    ap.add_argument("--server-root", type=Path, default=ROOT)
    ap.add_argument("--tmp", default=None)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="lamp-sites-", dir=args.tmp))
    data = work / "data"
    meta0 = json.loads((args.bundle / "bundle.json").read_text())
    truth = json.loads(args.truth.read_text())
    texts = [q for o in truth.get("objects", []) for q in (o.get("queries") or [])[:2]]
    starts = truth.get("starts") or []
    level = meta0["level"]
    base = f"http://127.0.0.1:{args.port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
    env.update(LAMP_DATA_DIR=str(data), LAMP_DEMO_PRESET="none", LAMP_VIEWER="0", LAMP_LOG_LEVEL="warning",
               LAMP_ADMIN_KEYS=ADMIN_KEY, LAMP_WORKERS="1", LAMP_MAP_MEMORY_MB=str(args.budget_mb),
               PYTHONPATH=str(args.server_root), OMP_NUM_THREADS="1")
    if args.load_wait_s is not None:
        env["LAMP_MAP_LOAD_WAIT_S"] = str(args.load_wait_s)
    if args.level_overhead_mb is not None:
        env["LAMP_MAP_LEVEL_OVERHEAD_MB"] = str(args.level_overhead_mb)
    if args.malloc_arena_max is not None:
        env["MALLOC_ARENA_MAX"] = str(args.malloc_arena_max)
    auth = {"Authorization": f"Bearer {ADMIN_KEY}"}
    log = open(work / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(args.port)],
                            cwd=args.server_root, env=env, stdout=log, stderr=subprocess.STDOUT)
    sampler = RssSampler(proc.pid)
    sampler.start()
    rng = random.Random(args.seed)
    sites = [f"site-{i:02d}" for i in range(args.sites)]

    def body(site: str) -> dict:
        s = starts[rng.randrange(len(starts))]
        return {"site_id": site, "goal": {"text": texts[rng.randrange(len(texts))]},
                "start": {"level_name": level, "position": {"x": s[0], "y": s[1], "z": s[2]}, "yaw": s[3]}}

    try:
        wait_ready(base, proc, 600)
        rss_ready = rss_mb(proc.pid)
        c = httpx.Client(base_url=base, timeout=300)
        import_s = []
        base_mb = None
        for i, site in enumerate(sites):
            dst = data / "incoming" / site
            shutil.copytree(args.bundle, dst)
            m = json.loads((dst / "bundle.json").read_text())
            m["site"] = site
            (dst / "bundle.json").write_text(json.dumps(m))
            t = time.perf_counter()
            r = c.put(f"/v1/admin/maps/{site}/{level}", json={"path": str(dst)}, headers=auth)
            r.raise_for_status()
            import_s.append(time.perf_counter() - t)
            if i == 0:  # the base: one level resident, encoder loaded
                assert c.post("/v1/query", json=body(site)).status_code == 200
                time.sleep(0.5)
                mem = c.get("/healthz").json()["memory"]
                # the level's counted arrays, not LAMP_MAP_LEVEL_OVERHEAD_MB: an estimate of what the count
                # misses must not lower the base it is checked against
                level_mb = (mem["resident"][0]["bytes"] - (mem.get("level_overhead_bytes") or 0)) / (1 << 20)
                base_mb = rss_mb(proc.pid) - level_mb
        mem = c.get("/healthz").json()["memory"]
        level_bytes = [r["bytes"] for r in mem["resident"]]
        print(f"bench: imported {len(sites)} sites (median {statistics.median(import_s):.2f} s each); "
              f"{len(mem['resident'])} resident, {len(mem['evicted'])} evicted; base {base_mb:.0f} MB", flush=True)
        # 1. sequential, each query classed warm or cold
        t_seq = sampler.samples[-1][0] if sampler.samples else 0.0
        warm, cold, statuses = [], [], {}
        for _ in range(args.queries):
            site = sites[rng.randrange(len(sites))]
            resident = {r["site_id"] for r in c.get("/healthz").json()["memory"]["resident"]}
            b = body(site)
            t = time.perf_counter()
            r = c.post("/v1/query", json=b)
            dt = (time.perf_counter() - t) * 1e3
            statuses[str(r.status_code)] = statuses.get(str(r.status_code), 0) + 1
            if r.status_code == 200:
                (warm if site in resident else cold).append(dt)
        seq_max = sampler.max_since(t_seq)
        # 2. concurrent clients on random sites
        t_con = sampler.samples[-1][0] if sampler.samples else 0.0
        con_status: dict[str, int] = {}
        con_lat: list[float] = []
        lock = threading.Lock()
        deadline = time.monotonic() + args.seconds

        def client(k: int) -> None:
            local = random.Random(args.seed * 1000 + k)
            with httpx.Client(base_url=base, timeout=300) as cc:
                while time.monotonic() < deadline:
                    site = sites[local.randrange(len(sites))]
                    s = starts[local.randrange(len(starts))]
                    b = {"site_id": site, "goal": {"text": texts[local.randrange(len(texts))]},
                         "start": {"level_name": level, "position": {"x": s[0], "y": s[1], "z": s[2]}, "yaw": s[3]}}
                    t = time.perf_counter()
                    try:
                        code = str(cc.post("/v1/query", json=b).status_code)
                    except httpx.TransportError as e:
                        code = type(e).__name__
                    with lock:
                        con_status[code] = con_status.get(code, 0) + 1
                        con_lat.append((time.perf_counter() - t) * 1e3)

        with ThreadPoolExecutor(args.clients) as pool:
            list(pool.map(client, range(args.clients)))
        con_max = sampler.max_since(t_con)
        mem_end = c.get("/healthz").json()["memory"]
        c.close()
    finally:
        stop_server(proc)
        sampler.stop.set()
        log.close()
    shutil.rmtree(work, ignore_errors=True)
    peak = max(r for _, r in sampler.samples)
    bound = args.budget_mb + (base_mb or 0.0)
    res = {
        "name": args.name, "bundle": str(args.bundle), "bundle_mb": round(sum(
            f.stat().st_size for f in args.bundle.iterdir() if f.is_file()) / 1e6, 2),
        "sites": args.sites, "budget_mb": args.budget_mb, "load_wait_s": mem_end.get("load_wait_s"),
        "level_resident_mb": round(statistics.median(level_bytes) / (1 << 20), 1) if level_bytes else None,
        "level_overhead_mb": round((mem_end.get("level_overhead_bytes") or 0) / (1 << 20), 2),
        "rss_growth_per_level_mb": round((seq_max - (base_mb or 0.0)) / max(1, len(level_bytes)), 2)
        if level_bytes else None,
        "malloc_arena_max": env.get("MALLOC_ARENA_MAX"),
        "resident_levels_end": len(mem_end["resident"]), "evicted_levels_end": len(mem_end["evicted"]),
        "import_s_median": round(statistics.median(import_s), 2),
        "rss_mb": {"ready_no_maps": round(rss_ready, 1), "base": round(base_mb or 0.0, 1), "bound": round(bound, 1),
                   "max_sequential": round(seq_max, 1), "max_concurrent": round(con_max, 1),
                   "max_whole_run": round(peak, 1)},
        "sequential": {"queries": args.queries, "statuses": statuses, "warm_ms": stats(warm), "cold_ms": stats(cold),
                       "hit_rate": round(len(warm) / max(len(warm) + len(cold), 1), 3)},
        "concurrent": {"clients": args.clients, "seconds": args.seconds, "statuses": con_status,
                       "queries_per_s": round(sum(con_status.values()) / args.seconds, 1), "latency_ms": stats(con_lat)},
        "registry": {k: mem_end.get(k) for k in ("hits", "loads", "evictions", "waited_loads", "loading_refusals",
                                                  "last_load_s")},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "loadavg_end": [round(x, 2) for x in os.getloadavg()]},
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"many_sites_{args.name}.json").write_text(json.dumps(res, indent=2))
    (args.out_dir / f"many_sites_{args.name}.md").write_text(markdown(res))
    print(json.dumps(res, indent=2))
    ok = all(k == "200" for k in list(statuses) + list(con_status))
    return 0 if ok else 1


def markdown(r: dict) -> str:
    s, q, m = r["sequential"], r["concurrent"], r["rss_mb"]
    return "\n".join([
        f"# Many sites under a memory budget — `{r['name']}`", "",
        f"One bundle (`{r['bundle']}`, {r['bundle_mb']} MB at rest) imported under {r['sites']} site ids into one "
        f"`lamp serve` process (one worker, no viewer) with `LAMP_MAP_MEMORY_MB={r['budget_mb']}` "
        f"(`LAMP_MAP_LOAD_WAIT_S={r['load_wait_s']}`). A resident level holds {r['level_resident_mb']} MB "
        f"(`/healthz` memory, of which {r.get('level_overhead_mb', 0)} MB `LAMP_MAP_LEVEL_OVERHEAD_MB`; RSS grew "
        f"{r.get('rss_growth_per_level_mb')} MB a resident level over the base; "
        f"`MALLOC_ARENA_MAX={r.get('malloc_arena_max')}`); {r['resident_levels_end']} levels resident, {r['evicted_levels_end']} evicted at the end. "
        f"Import (copy, verify, store, load) median {r['import_s_median']} s. Machine: {r['machine']['cpus']} CPUs, "
        f"load average at the end {r['machine']['loadavg_end']}. Command: `{r['command']}`.", "",
        "| | value |", "|---|---:|",
        f"| RSS ready, no maps (MB) | {m['ready_no_maps']} |",
        f"| process base: RSS after the first query less its level's counted arrays (MB) | {m['base']} |",
        f"| bound: budget + base (MB) | {m['bound']} |",
        f"| RSS max, sequential phase (MB) | {m['max_sequential']} |",
        f"| RSS max, concurrent phase (MB) | {m['max_concurrent']} |",
        f"| RSS max, whole run incl. imports (MB) | {m['max_whole_run']} |",
        f"| sequential queries: statuses | {s['statuses']} |",
        f"| hit rate (resident when asked) | {s['hit_rate']} |",
        f"| warm latency ms p50 / p90 / max (n) | {s['warm_ms'].get('p50')} / {s['warm_ms'].get('p90')} / "
        f"{s['warm_ms'].get('max')} ({s['warm_ms']['n']}) |",
        f"| cold latency ms p50 / p90 / max (n; the level loaded within the request) | {s['cold_ms'].get('p50')} / "
        f"{s['cold_ms'].get('p90')} / {s['cold_ms'].get('max')} ({s['cold_ms']['n']}) |",
        f"| concurrent: {q['clients']} clients, {q['seconds']} s: statuses | {q['statuses']} |",
        f"| concurrent: queries/s, latency p50 / p90 / max ms | {q['queries_per_s']}, {q['latency_ms'].get('p50')} / "
        f"{q['latency_ms'].get('p90')} / {q['latency_ms'].get('max')} |",
        f"| registry counters at the end | {r['registry']} |", ""])


if __name__ == "__main__":
    sys.exit(main())
