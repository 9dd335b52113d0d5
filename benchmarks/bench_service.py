"""Service throughput and latency through real HTTP.

Starts ``lamp serve`` (falls back to ``python -m app serve``) on 127.0.0.1 with the
simulated demo site of ``--preset`` (built once and cached in ``--data-dir``), waits for
``/readyz``, then sends ``POST /v1/query`` from 1, 4 and 16 concurrent clients (threads,
one ``httpx.Client`` each) and reports queries/s and client-side latency p50/p90/p99,
bounded per concurrency level by ``--queries`` and ``--max-seconds``. Queries cycle over
the simulator's ground-truth phrasings and start poses; each distinct text is sent once
before timing, so the numbers are for cached text embeddings (the service caches them)
and the cold text-embedding cost is reported separately.

Writes ``benchmarks/results/service_<preset>.json`` and ``.md``.

    python benchmarks/bench_service.py --preset tiny
    python benchmarks/bench_service.py --preset small --queries 300 --max-seconds 120
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_command() -> list[str]:
    lamp = shutil.which("lamp")
    if lamp:
        ok = subprocess.run([lamp, "serve", "--help"], capture_output=True, timeout=120)
        if ok.returncode == 0:
            return [lamp, "serve"]
    return [sys.executable, "-m", "app", "serve"]


def percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    k = (len(s) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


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
        time.sleep(1.0)
    raise TimeoutError(f"server not ready after {timeout:.0f} s")


def query_bodies(base: str, data_dir: Path, preset: str, seed: int, top_k: int) -> list[dict]:
    spec = httpx.get(f"{base}/openapi.json", timeout=30).json()
    ex = spec["paths"]["/v1/query"]["post"]["requestBody"]["content"]["application/json"]["examples"]
    example = ex["text_goal"]["value"]
    truth_p = data_dir / "demo" / f"{preset}-seed{seed}" / "sim" / "truth.json"
    texts, starts = [example["goal"]["text"]], [example["start"]]
    if truth_p.is_file():
        truth = json.loads(truth_p.read_text())
        texts = [q for o in truth.get("objects", []) for q in (o.get("queries") or [])[:2]] or texts
        level = example["start"].get("level_name")
        starts = [{"level_name": level, "position": {"x": s[0], "y": s[1], "z": s[2]}, "yaw": s[3]}
                  for s in truth.get("starts", [])] or starts
    bodies = []
    for i, text in enumerate(texts):
        bodies.append({"site_id": example["site_id"], "goal": {"text": text}, "start": starts[i % len(starts)],
                       "options": {"top_k": top_k}})
    return bodies


def run_level(base: str, bodies: list[dict], clients: int, n_queries: int, max_seconds: float) -> dict:
    lat: list[float] = []
    server_ms: list[float] = []
    errors: dict[str, int] = {}
    lock = threading.Lock()
    counter = iter(range(n_queries))
    deadline = time.monotonic() + max_seconds

    def worker() -> None:
        with httpx.Client(base_url=base, timeout=120) as client:
            while time.monotonic() < deadline:
                with lock:
                    i = next(counter, None)
                if i is None:
                    return
                body = bodies[i % len(bodies)]
                t0 = time.perf_counter()
                try:
                    r = client.post("/v1/query", json=body)
                    dt = time.perf_counter() - t0
                    ok = r.status_code == 200
                    key = None if ok else f"HTTP {r.status_code}"
                    srv = r.json()["timing_ms"]["total"] if ok else None
                except httpx.HTTPError as e:
                    dt, ok, key, srv = time.perf_counter() - t0, False, type(e).__name__, None
                with lock:
                    if ok:
                        lat.append(dt * 1e3)
                        server_ms.append(srv)
                    else:
                        errors[key] = errors.get(key, 0) + 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    return {
        "clients": clients, "completed": len(lat), "errors": errors, "seconds": round(elapsed, 3),
        "queries_per_s": round(len(lat) / elapsed, 2) if elapsed > 0 else 0.0,
        "latency_ms": {"p50": round(percentile(lat, 0.5), 2), "p90": round(percentile(lat, 0.9), 2),
                       "p99": round(percentile(lat, 0.99), 2),
                       "mean": round(statistics.fmean(lat), 2) if lat else float("nan")},
        "server_total_ms_p50": round(percentile(server_ms, 0.5), 2),
    }


def markdown(res: dict) -> str:
    m = res["machine"]
    lines = [
        f"# Service benchmark — `{res['preset']}` preset",
        "",
        f"`POST /v1/query` through real HTTP to `{' '.join(res['command'])}` on 127.0.0.1 (one uvicorn "
        f"worker), site `{res['site_id']}` (simulated sensor), {res['distinct_texts']} distinct goal texts "
        f"(text embeddings cached after the warm-up pass), options `{json.dumps(res['options'])}`.",
        "",
        f"Machine: {m['cpus']} CPUs, {m['platform']}, Python {m['python']}; load average at start "
        f"{m['loadavg_start']}. Ready after {res['ready_s']:.1f} s "
        f"({'demo reused from the cache' if res['demo_cached'] else 'includes simulating and building the demo'}).",
        "",
        "| clients | completed | errors | queries/s | p50 ms | p90 ms | p99 ms | server p50 ms |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for lv in res["levels"]:
        lat = lv["latency_ms"]
        lines.append(f"| {lv['clients']} | {lv['completed']} | {sum(lv['errors'].values())} | "
                     f"{lv['queries_per_s']} | {lat['p50']} | {lat['p90']} | {lat['p99']} | "
                     f"{lv['server_total_ms_p50']} |")
    cold = res["cold_text_embed_ms"]
    lines += ["", f"Cold text embedding (first use of a text, server side): median {cold['p50']} ms over "
                  f"{cold['n']} texts.", "",
              "Latency is client-side wall time per request; *server* is the service's own `timing_ms.total`. "
              "Each concurrency level is bounded by the query count and the time limit shown in the JSON.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small", "campus"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data-dir", type=Path, default=None,
                    help="service data dir (default .lamp/bench-data/<preset>; reused so the demo is built once)")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--concurrency", default="1,4,16")
    ap.add_argument("--queries", type=int, default=200, help="queries per concurrency level (upper bound)")
    ap.add_argument("--max-seconds", type=float, default=60.0, help="time limit per concurrency level")
    ap.add_argument("--ready-timeout", type=float, default=3600.0)
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    data_dir = (args.data_dir or ROOT / ".lamp" / "bench-data" / args.preset).resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    port = args.port or free_port()
    base = f"http://127.0.0.1:{port}"
    cmd = serve_command()
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
    env.update(LAMP_DATA_DIR=str(data_dir), LAMP_DEMO_PRESET=args.preset, LAMP_DEMO_SEED=str(args.seed),
               LAMP_VIEWER="0", LAMP_LOG_LEVEL="info",
               PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""))
    log_path = data_dir / "bench-server.log"
    demo_cached = (data_dir / "demo" / f"{args.preset}-seed{args.seed}" / "demo.json").is_file()
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"bench: starting {' '.join(cmd)} on {base} (data {data_dir}, log {log_path})", flush=True)
    with open(log_path, "w") as log:
        proc = subprocess.Popen([*cmd, "--host", "127.0.0.1", "--port", str(port)], cwd=ROOT, env=env,
                                stdout=log, stderr=subprocess.STDOUT)
    try:
        ready_s = wait_ready(base, proc, args.ready_timeout)
        print(f"bench: ready after {ready_s:.1f} s", flush=True)
        bodies = query_bodies(base, data_dir, args.preset, args.seed, args.top_k)
        cold = []
        with httpx.Client(base_url=base, timeout=300) as c:
            for b in {b["goal"]["text"]: b for b in bodies}.values():  # warm-up: each text once
                r = c.post("/v1/query", json=b)
                r.raise_for_status()
                cold.append(r.json()["timing_ms"]["text_embed"])
        levels = []
        for n in (int(x) for x in args.concurrency.split(",")):
            lv = run_level(base, bodies, n, args.queries, args.max_seconds)
            print(f"bench: {n:>2} clients: {lv['queries_per_s']} q/s, p50 {lv['latency_ms']['p50']} ms, "
                  f"p99 {lv['latency_ms']['p99']} ms, errors {lv['errors']}", flush=True)
            levels.append(lv)
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    res = {
        "preset": args.preset, "seed": args.seed, "site_id": bodies[0]["site_id"], "command": cmd,
        "distinct_texts": len({b["goal"]["text"] for b in bodies}), "options": bodies[0]["options"],
        "demo_cached": demo_cached, "queries_per_level": args.queries, "max_seconds_per_level": args.max_seconds, "ready_s": ready_s,
        "cold_text_embed_ms": {"n": len(cold), "p50": round(percentile(cold, 0.5), 2)},
        "levels": levels,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_start": [round(x, 2) for x in load0] if load0 else None},
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"service_{args.preset}.json").write_text(json.dumps(res, indent=2))
    (args.out_dir / f"service_{args.preset}.md").write_text(markdown(res))
    print(f"bench: wrote {args.out_dir / f'service_{args.preset}.md'}")
    return 0 if all(not lv["errors"] for lv in levels) else 1


if __name__ == "__main__":
    sys.exit(main())
