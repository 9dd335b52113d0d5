"""Service throughput and latency through real HTTP, from one asyncio load generator.

Starts ``lamp serve`` (``python -m app serve`` from ``--server-root``) on 127.0.0.1, serving
either the simulated demo site of ``--preset`` (built once and cached in ``--data-dir``) or
a prebuilt ``--bundle`` (imported through the admin API), waits for ``/readyz``, then sends
``POST /v1/query`` from 1, 4, 16 and 64 concurrent clients. The clients are coroutines of
ONE asyncio process sharing one ``aiohttp.ClientSession`` (keep-alive connections, one per
client, reused; answers parsed with orjson), so the load generator costs the server little CPU: a thread per client
with its own blocking client (the previous version) competed with the server for the same
two cores.

Each level runs for ``--seconds`` (after ``--warmup-seconds`` at that concurrency) and
reports queries/s, client-side latency p50/p90/p99, the server's own ``timing_ms`` (total,
coarse, fine) and errors by status. Queries cycle over the simulator's ground-truth
phrasings and start poses; each distinct text is sent once before timing (the service
caches text embeddings), and the cold text-embedding cost is reported apart. Also
reported: the server's resident memory (``VmRSS``/``VmHWM``) when ready and after the
load, and heatmap latency (first and repeated requests of one grid).

Writes ``benchmarks/results/service_<name>.json`` and ``.md`` (``<name>``: ``--name`` or the
preset).

    python benchmarks/bench_service.py --preset small
    python benchmarks/bench_service.py --bundle /path/to/city-bundle --truth /path/to/truth.json --name city
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import aiohttp
import httpx
import orjson

ROOT = Path(__file__).resolve().parents[1]
ADMIN_KEY = "bench-admin-key-0123456789abcdef"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    k = (len(s) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (``lamp serve --workers N``: the supervisor and its workers)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def rss_mb(pid: int) -> dict[str, float]:
    """``VmRSS`` (now) and ``VmHWM`` (peak) summed over the server's processes, MB (with
    several workers also ``per_process``: the largest one's RSS)."""
    tot = {"VmRSS": 0.0, "VmHWM": 0.0}
    largest = 0.0
    pids = process_tree(pid)
    for p in pids:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith(("VmRSS:", "VmHWM:")):
                    k, v = line.split(":", 1)
                    mb = int(v.split()[0]) / 1024
                    tot[k] += mb
                    if k == "VmRSS":
                        largest = max(largest, mb)
        except OSError:
            pass
    pss = 0.0  # shared pages divided among the processes that map them (forked workers share)
    for p in pids:
        try:
            pss += next(int(x.split()[1]) for x in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines()
                        if x.startswith("Pss:")) / 1024
        except (OSError, StopIteration):
            pass
    out = {"rss_mb": round(tot["VmRSS"], 1), "peak_rss_mb": round(tot["VmHWM"], 1), "pss_mb": round(pss, 1)}
    if len(pids) > 1:
        out.update(processes=len(pids), largest_rss_mb=round(largest, 1))
    return out


def cpu_seconds(pid: int) -> float:
    """User + system CPU time (s) of the server's processes, all threads (``/proc/<pid>/stat``)."""
    total = 0.0
    for p in process_tree(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def wait_ready(base: str, proc: subprocess.Popen, timeout: float) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode} before it was ready")
        try:
            if httpx.get(f"{base}/readyz", timeout=5).status_code == 200:
                return time.monotonic() - t0
        except httpx.TransportError:
            pass
        time.sleep(0.5)
    raise TimeoutError(f"server not ready after {timeout:.0f} s")


def stop_server(proc: subprocess.Popen, grace: float = 30.0) -> None:
    """SIGTERM the server, SIGKILL it after ``grace`` seconds."""
    proc.terminate()
    try:
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def wait_all_workers(base: str, site_id: str, level: str, workers: int, timeout: float) -> None:
    """Until ``/healthz`` (a new connection each time: the kernel hands it to any worker) has shown
    every slot serving ``site_id/level`` at its newest version."""
    deadline = time.monotonic() + timeout
    newest, seen = 0, {}
    while time.monotonic() < deadline:
        h = httpx.get(f"{base}/healthz", timeout=30).json()
        v = max([m["version"] for m in h.get("maps", []) if (m["site_id"], m["level_name"]) == (site_id, level)]
                or [0])
        newest = max(newest, v)
        seen[(h.get("worker") or {}).get("slot")] = v
        if len(seen) >= workers and all(x == newest for x in seen.values()):
            return
        time.sleep(0.1)
    raise TimeoutError(f"not every worker serves {site_id}/{level} after {timeout:.0f} s: {seen}")


def import_bundle(base: str, data_dir: Path, bundle: Path) -> dict:
    """Copy ``bundle`` into the data dir (server-side imports must lie there) and PUT it."""
    meta = json.loads((bundle / "bundle.json").read_text())
    dest = data_dir / "incoming" / bundle.name
    if not dest.exists():
        shutil.copytree(bundle, dest)
    r = httpx.put(f"{base}/v1/admin/maps/{meta['site']}/{meta['level']}", json={"path": str(dest)},
                  headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=3600)
    r.raise_for_status()
    return meta


def query_bodies(site_id: str, level: str, truth: dict | None, top_k: int) -> list[dict]:
    texts = [q for o in (truth or {}).get("objects", []) for q in (o.get("queries") or [])[:2]]
    starts = [{"level_name": level, "position": {"x": s[0], "y": s[1], "z": s[2]}, "yaw": s[3]}
              for s in (truth or {}).get("starts", [])]
    if not texts or not starts:
        raise SystemExit("no ground-truth queries: give --truth (the simulator's truth.json)")
    return [{"site_id": site_id, "goal": {"text": t}, "start": starts[i % len(starts)], "options": {"top_k": top_k}}
            for i, t in enumerate(texts)]


def demo_target(base: str, data_dir: Path, preset: str, seed: int) -> tuple[str, str, dict | None]:
    spec = httpx.get(f"{base}/openapi.json", timeout=30).json()
    ex = spec["paths"]["/v1/query"]["post"]["requestBody"]["content"]["application/json"]["examples"]
    example = ex["text_goal"]["value"]
    truth_p = data_dir / "demo" / f"{preset}-seed{seed}" / "sim" / "truth.json"
    truth = json.loads(truth_p.read_text()) if truth_p.is_file() else None
    return example["site_id"], example["start"].get("level_name") or "L1", truth


async def run_level(base: str, bodies: list[dict], clients: int, seconds: float, warmup: float,
                    server_pid: int) -> dict:
    lat: list[float] = []
    sizes: list[int] = []  # answer bytes (200s)
    server: dict[str, list[float]] = {"total": [], "coarse": [], "fine": []}
    errors: dict[str, int] = {}
    counter = 0
    payloads = [orjson.dumps(b) for b in bodies]
    # aiohttp (C HTTP parser) + orjson: ~1/3 of httpx's CPU per 130 KB answer, which on 2 cores
    # is CPU the server does not have to share with its load generator.
    connector = aiohttp.TCPConnector(limit=clients, force_close=False)
    timeout = aiohttp.ClientTimeout(total=300)
    headers = {"Content-Type": "application/json"}
    async with aiohttp.ClientSession(base_url=base, connector=connector, timeout=timeout) as client:
        start = time.perf_counter()
        t_measure = start + warmup
        t_end = t_measure + seconds

        async def worker() -> None:
            nonlocal counter
            while True:
                now = time.perf_counter()
                if now >= t_end:
                    return
                body = payloads[counter % len(payloads)]
                counter += 1
                t0 = time.perf_counter()
                try:
                    async with client.post("/v1/query", data=body, headers=headers) as r:
                        raw = await r.read()
                    dt = time.perf_counter() - t0
                    key = None if r.status == 200 else f"HTTP {r.status}"
                    timing = orjson.loads(raw).get("timing_ms", {}) if key is None else {}
                except (aiohttp.ClientError, asyncio.TimeoutError) as e:
                    dt, key, timing = time.perf_counter() - t0, type(e).__name__, {}
                if t0 < t_measure or t0 + dt > t_end:
                    continue  # only requests wholly inside the measured window count
                if key is None:
                    lat.append(dt * 1e3)
                    sizes.append(len(raw))
                    for k in server:
                        if k in timing:
                            server[k].append(float(timing[k]))
                else:
                    errors[key] = errors.get(key, 0) + 1

        cpu: dict[str, float] = {}

        async def cpu_window() -> None:  # CPU time of server and load generator over the measured window
            await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
            s0, c0 = cpu_seconds(server_pid), time.process_time()
            await asyncio.sleep(max(0.0, t_end - time.perf_counter()))
            cpu["server"], cpu["client"] = cpu_seconds(server_pid) - s0, time.process_time() - c0

        await asyncio.gather(cpu_window(), *(worker() for _ in range(clients)))
    n = max(len(lat), 1)
    return {
        "clients": clients, "completed": len(lat), "errors": errors, "seconds": seconds,
        "queries_per_s": round(len(lat) / seconds, 2),
        "latency_ms": {"p50": round(percentile(lat, 0.5), 2), "p90": round(percentile(lat, 0.9), 2),
                       "p99": round(percentile(lat, 0.99), 2),
                       "mean": round(statistics.fmean(lat), 2) if lat else None},
        "server_ms_p50": {k: round(percentile(v, 0.5), 2) for k, v in server.items() if v},
        "cpu_ms_per_query": {"server": round(cpu["server"] * 1e3 / n, 2), "client": round(cpu["client"] * 1e3 / n, 2)},
        "server_cpu_share": round(cpu["server"] / seconds, 2),
        "answer_bytes": {"median": int(statistics.median(sizes)) if sizes else None,
                         "max": max(sizes) if sizes else None},
    }


def heatmap_timing(base: str, site_id: str, level: str, texts: list[str]) -> dict:
    """Default heatmaps (JSON) of ``texts`` (embeddings already cached): the first, then the rest."""
    url = f"{base}/v1/sites/{site_id}/levels/{level}/heatmap"
    out = []
    with httpx.Client(timeout=300) as c:
        for text in texts:
            t = time.perf_counter()
            r = c.get(url, params={"text": text})
            out.append(((time.perf_counter() - t) * 1e3, r.status_code, len(r.content)))
    cells = None
    try:
        d = r.json()
        cells = len(d["xs"]) * len(d["ys"])
    except Exception:  # noqa: BLE001 - a failed heatmap shows in the status codes
        pass
    return {"first_ms": round(out[0][0], 1), "repeat_ms_p50": round(percentile([o[0] for o in out[1:]], 0.5), 1),
            "status": sorted({o[1] for o in out}), "cells": cells, "bytes": out[-1][2]}


def _kb(b: dict | None) -> str:
    if not b or b.get("median") is None:
        return "—"
    return f"{b['median'] / 1e3:.1f} / {b['max'] / 1e3:.1f}"


def markdown(res: dict) -> str:
    m = res["machine"]
    lines = [
        f"# Service benchmark — `{res['name']}`",
        "",
        f"`POST /v1/query` through real HTTP to `{' '.join(res['command'])}` on 127.0.0.1 ({res.get('server_workers') or 1} "
        f"worker process(es){'' if res.get('server_workers_given') else ', the count lamp serve picked'}, server torch threads: {res['server_threads'] or 'service default'}), site `{res['site_id']}` "
        f"(simulated sensor, {res['nodes']} graph nodes), {res['distinct_texts']} distinct goal texts (embeddings "
        f"cached after the warm-up pass), options `{json.dumps(res['options'])}`. Load generator: one asyncio "
        f"process, one shared `aiohttp.ClientSession` with a keep-alive connection per client, answers parsed with orjson; each level measured "
        f"for {res['seconds_per_level']} s after {res['warmup_seconds']} s of warm-up at that concurrency.",
        "",
        f"Machine: {m['cpus']} CPUs, {m['platform']}, Python {m['python']}; load average at start "
        f"{m['loadavg_start']}, at end {m['loadavg_end']} (the server's own load included; "
        f"{'other work was running on the machine' if m['loaded'] else 'quiet machine at start'}). "
        f"Ready after {res['ready_s']:.1f} s.",
        "",
        "| clients | completed | errors | queries/s | p50 ms | p90 ms | p99 ms | server total p50 ms "
        "| coarse p50 | fine p50 | server CPU ms/query | cores the server got | answer KB median / max |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for lv in res["levels"]:
        lat, srv = lv["latency_ms"], lv["server_ms_p50"]
        lines.append(f"| {lv['clients']} | {lv['completed']} | {sum(lv['errors'].values())} | "
                     f"{lv['queries_per_s']} | {lat['p50']} | {lat['p90']} | {lat['p99']} | "
                     f"{srv.get('total', '—')} | {srv.get('coarse', '—')} | {srv.get('fine', '—')} | "
                     f"{lv['cpu_ms_per_query']['server']} | {lv['server_cpu_share']} | {_kb(lv.get('answer_bytes'))} |")
    cold, mem, hm = res["cold_text_embed_ms"], res["memory"], res["heatmap"]
    lines += ["", f"Cold text embedding (first use of a text, server side): median {cold['p50']} ms over "
                  f"{cold['n']} texts.",
              f"Server memory (summed over its processes): RSS {mem['ready']['rss_mb']} MB when ready "
              f"(PSS {mem['ready'].get('pss_mb', '—')} MB), {mem['after']['rss_mb']} MB after the load "
              f"(PSS {mem['after'].get('pss_mb', '—')} MB; peak RSS {mem['after']['peak_rss_mb']} MB).",
              f"Heatmap ({hm['cells']} cells): first {hm['first_ms']} ms, then p50 {hm['repeat_ms_p50']} ms "
              f"(status {hm['status']}).", "",
              "Latency is client-side wall time per request; *server* is the service's own `timing_ms` "
              "(with batching it includes the wait in the batch queue). *Server CPU ms/query* is the server "
              "process's CPU time over the measured window divided by the queries answered; *cores the server "
              "got* is that CPU time over the window's length (2.0 = both cores): on a machine shared with "
              "other work it shows how much of the machine the server actually had.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="small", help="demo preset served when no --bundle is given")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bundle", type=Path, help="serve this prebuilt bundle instead of a demo")
    ap.add_argument("--truth", type=Path, help="the simulator's truth.json of --bundle (queries, starts)")
    ap.add_argument("--name", help="results name (default: the preset)")
    ap.add_argument("--data-dir", type=Path, default=None,
                    help="service data dir (default .lamp/bench-data/<name>; reused so a demo is built once)")
    ap.add_argument("--server-root", type=Path, default=ROOT, help="source tree the server runs from")
    ap.add_argument("--server-threads", type=int, default=None, help="LAMP_TORCH_THREADS of the server")
    ap.add_argument("--server-workers", type=int, default=None, help="LAMP_WORKERS of the server (lamp serve "
                                                                      "--workers; CPU and RSS are summed over them)")
    ap.add_argument("--server-env", action="append", default=[], metavar="K=V", help="extra server env")
    ap.add_argument("--concurrency", default="1,4,16,64")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per concurrency level")
    ap.add_argument("--warmup-seconds", type=float, default=3.0)
    ap.add_argument("--ready-timeout", type=float, default=3600.0)
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--option", action="append", default=[], metavar="K=JSON",
                    help="extra query option, e.g. fine=true (repeatable)")
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    name = args.name or (args.bundle.name if args.bundle else args.preset)
    data_dir = (args.data_dir or ROOT / ".lamp" / "bench-data" / name).resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "app", "serve"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
    env.update(LAMP_DATA_DIR=str(data_dir), LAMP_DEMO_PRESET="none" if args.bundle else args.preset,
               LAMP_DEMO_SEED=str(args.seed), LAMP_VIEWER="0", LAMP_LOG_LEVEL="warning", LAMP_ADMIN_KEYS=ADMIN_KEY,
               PYTHONPATH=str(args.server_root) + os.pathsep + env.get("PYTHONPATH", ""))
    if args.server_threads is not None:
        env["LAMP_TORCH_THREADS"] = str(args.server_threads)
    if args.server_workers is not None:
        env["LAMP_WORKERS"] = str(args.server_workers)
    for kv in args.server_env:
        k, _, v = kv.partition("=")
        env[k] = v
    log_path = data_dir / "bench-server.log"
    load0 = os.getloadavg()
    print(f"bench: starting {' '.join(cmd)} from {args.server_root} on {base} (data {data_dir})", flush=True)
    with open(log_path, "w") as log:
        proc = subprocess.Popen([*cmd, "--host", "127.0.0.1", "--port", str(port)], cwd=args.server_root, env=env,
                                stdout=log, stderr=subprocess.STDOUT)
    try:
        ready_s = wait_ready(base, proc, args.ready_timeout)
        if args.bundle:
            t = time.monotonic()
            meta = import_bundle(base, data_dir, args.bundle.resolve())
            ready_s += time.monotonic() - t
            site_id, level = meta["site"], meta["level"]
            truth = json.loads(args.truth.read_text()) if args.truth else None
        else:
            site_id, level, truth = demo_target(base, data_dir, args.preset, args.seed)
        # the count the server runs (lamp serve picks one when LAMP_WORKERS is not given)
        workers = int((httpx.get(f"{base}/healthz", timeout=30).json().get("worker") or {}).get("workers") or 1)
        if workers > 1:  # every worker serving the map, not only the one that imported it
            t = time.monotonic()
            wait_all_workers(base, site_id, level, workers, args.ready_timeout)
            ready_s += time.monotonic() - t
        print(f"bench: ready after {ready_s:.1f} s", flush=True)
        site = httpx.get(f"{base}/v1/sites/{site_id}", timeout=30).json()
        nodes = sum(lv.get("node_count", 0) for lv in site.get("levels", []))
        bodies = query_bodies(site_id, level, truth, args.top_k)
        for kv in args.option:
            k, _, v = kv.partition("=")
            for b in bodies:
                b["options"][k] = json.loads(v)
        mem_ready = rss_mb(proc.pid)
        cold = []
        with httpx.Client(base_url=base, timeout=300) as c:
            for b in {b["goal"]["text"]: b for b in bodies}.values():  # warm-up: each text once
                r = c.post("/v1/query", json=b)
                r.raise_for_status()
                cold.append(r.json().get("timing_ms", {}).get("text_embed", float("nan")))
        levels = []
        for n in (int(x) for x in args.concurrency.split(",")):
            lv = asyncio.run(run_level(base, bodies, n, args.seconds, args.warmup_seconds, proc.pid))
            print(f"bench: {n:>2} clients: {lv['queries_per_s']} q/s, p50 {lv['latency_ms']['p50']} ms, "
                  f"p99 {lv['latency_ms']['p99']} ms, server {lv['server_ms_p50']}, cpu/query {lv['cpu_ms_per_query']}, "
                  f"server cores {lv['server_cpu_share']}, errors {lv['errors']}",
                  flush=True)
            levels.append(lv)
        mem_after = rss_mb(proc.pid)
        heat = heatmap_timing(base, site_id, level, list({b["goal"]["text"]: 0 for b in bodies})[:6])
        print(f"bench: heatmap {heat}; memory ready {mem_ready}, after {mem_after}", flush=True)
    finally:
        stop_server(proc, 20)
    load1 = os.getloadavg()
    cpus = os.cpu_count() or 1
    res = {
        "name": name, "preset": None if args.bundle else args.preset, "bundle": str(args.bundle) if args.bundle else None,
        "seed": args.seed, "site_id": site_id, "nodes": nodes, "command": cmd, "server_root": str(args.server_root),
        "server_threads": args.server_threads, "server_workers": workers, "server_workers_given": args.server_workers,
        "server_env": args.server_env,
        "distinct_texts": len({b["goal"]["text"] for b in bodies}), "options": bodies[0]["options"],
        "seconds_per_level": args.seconds, "warmup_seconds": args.warmup_seconds, "ready_s": round(ready_s, 1),
        "cold_text_embed_ms": {"n": len(cold), "p50": round(percentile(cold, 0.5), 2)},
        "levels": levels, "memory": {"ready": mem_ready, "after": mem_after}, "heatmap": heat,
        "machine": {"cpus": cpus, "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_start": [round(x, 2) for x in load0], "loadavg_end": [round(x, 2) for x in load1],
                    "loaded": load0[0] > 0.5 * cpus},
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"service_{name}.json").write_text(json.dumps(res, indent=2))
    (args.out_dir / f"service_{name}.md").write_text(markdown(res))
    print(f"bench: wrote {args.out_dir / f'service_{name}.md'}")
    return 0 if all(not lv["errors"] for lv in levels) else 1


if __name__ == "__main__":
    sys.exit(main())
