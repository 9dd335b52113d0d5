"""Soak test of the service: 16 clients for 5 minutes through two hot swaps and a kill -9.

Starts ``python -m app serve`` on 127.0.0.1 serving the simulated demo site of ``--preset``
(built once and cached), then runs ``--clients`` asyncio clients sending ``POST /v1/query``
(ground-truth phrasings and starts of the simulator, keep-alive connections) for
``--seconds``, while a scheduler

* at ``--swap-path-at`` s replaces the level with ``PUT /v1/admin/maps/{site}/{level}`` and a
  server-side path (a copy of the bundle with a new map id inside the data dir);
* at ``--swap-upload-at`` s replaces it again by uploading the bundle as a ``.tar.gz``;
* at ``--kill-at`` s kills the server with SIGKILL and restarts it at once on the same data
  dir (start-up runs the crash clean-up, then loads the maps from the database).

Every request is recorded (start, end, status, ``map_version``). Reported per 30-s window:
successes, failures (apart: those while the server was down, i.e. in flight at the kill or
sent before the restarted server answered ``/readyz``), p50/p99 latency; the server's RSS
every second (per process life, its spread after ``--warmup`` s); stale answers (a query
sent after a swap's response that still answers from an older ``map_version``); the
downtime. Writes ``benchmarks/results/soak_<preset>.json`` and ``.md``.

    python benchmarks/bench_soak.py --preset tiny
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import free_port, percentile, query_bodies, rss_mb  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ADMIN_KEY = "soak-admin-key-0123456789abcdef"


class Server:
    """One ``python -m app serve`` process at a time on a fixed port and data dir."""

    def __init__(self, data_dir: Path, port: int, preset: str, threads: int, log: Path) -> None:
        self.data_dir, self.port, self.preset, self.threads = data_dir, port, preset, threads
        self.base = f"http://127.0.0.1:{port}"
        self.log = open(log, "ab")
        self.proc: subprocess.Popen | None = None
        self.cmd = [sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port),
                    "--log-level", "warning"]

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
        env.update(LAMP_DATA_DIR=str(self.data_dir), LAMP_DEMO_PRESET=self.preset, LAMP_VIEWER="0",
                   LAMP_ADMIN_KEYS=ADMIN_KEY, LAMP_TORCH_THREADS=str(self.threads), OMP_NUM_THREADS="1",
                   PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen(self.cmd, cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT)

    async def wait_ready(self, timeout: float = 900) -> float:
        t0 = time.monotonic()
        async with httpx.AsyncClient(timeout=5) as c:
            while time.monotonic() - t0 < timeout:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"server exited with {self.proc.returncode}")
                try:
                    if (await c.get(f"{self.base}/readyz")).status_code == 200:
                        return time.monotonic() - t0
                except httpx.TransportError:
                    pass
                await asyncio.sleep(0.1)
        raise TimeoutError("server not ready")

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.log.close()


def bundle_copy(src: Path, dst: Path) -> Path:
    """A copy of bundle ``src`` with a new ``map_id`` (so its import is a new version)."""
    shutil.copytree(src, dst)
    meta = json.loads((dst / "bundle.json").read_text())
    meta["map_id"] = uuid.uuid4().hex
    (dst / "bundle.json").write_text(json.dumps(meta, indent=2))
    return dst


async def soak(args, server: Server, bodies: list[dict], site: str, level: str, bundle: Path) -> dict:
    from app.store import bundle_archive_bytes

    t0 = time.monotonic()
    reqs: list[tuple[float, float, int | str, int | None]] = []  # (start, end, status, map_version)
    events: list[dict] = []
    rss: list[tuple[float, int, float | None]] = []
    down = {"kill": None, "ready": None}
    stop_at = t0 + args.seconds
    auth = {"Authorization": f"Bearer {ADMIN_KEY}"}
    url = f"/v1/admin/maps/{site}/{level}"
    swap_src = bundle_copy(bundle, server.data_dir / "incoming" / f"soak-{uuid.uuid4().hex[:8]}")
    upload = bundle_archive_bytes(bundle_copy(bundle, server.data_dir / "incoming" / f"soak-{uuid.uuid4().hex[:8]}"))

    async def client(i: int) -> None:
        limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
        async with httpx.AsyncClient(base_url=server.base, timeout=60, limits=limits) as c:
            k = i
            while time.monotonic() < stop_at:
                body = bodies[k % len(bodies)]
                k += len(bodies) // args.clients + 1
                s = time.monotonic()
                try:
                    r = await c.post("/v1/query", json=body)
                    version = r.json().get("map_version") if r.status_code == 200 else None
                    reqs.append((s - t0, time.monotonic() - t0, r.status_code, version))
                except (httpx.HTTPError, ValueError) as e:
                    reqs.append((s - t0, time.monotonic() - t0, type(e).__name__, None))
                    await asyncio.sleep(0.2)  # the server is down: do not spin

    async def sampler() -> None:
        while time.monotonic() < stop_at:
            p = server.proc
            rss.append((time.monotonic() - t0, p.pid, rss_mb(p.pid)["rss_mb"] if p.poll() is None else None))
            await asyncio.sleep(1.0)

    async def at(t: float) -> None:
        await asyncio.sleep(max(0.0, t0 + t - time.monotonic()))

    async def scheduler() -> None:
        async with httpx.AsyncClient(base_url=server.base, timeout=600, headers=auth) as c:
            await at(args.swap_path_at)
            s = time.monotonic()
            r = await c.put(url, json={"path": str(swap_src)})
            events.append({"event": "swap_by_path", "sent_s": round(s - t0, 3), "done_s": round(time.monotonic() - t0, 3),
                           "status": r.status_code, "version": r.json().get("version")})
            await at(args.swap_upload_at)
            s = time.monotonic()
            r = await c.put(url, content=upload, headers={"content-type": "application/gzip"})
            events.append({"event": "swap_by_upload", "sent_s": round(s - t0, 3),
                           "done_s": round(time.monotonic() - t0, 3), "status": r.status_code,
                           "version": r.json().get("version"), "bytes": len(upload)})
        await at(args.kill_at)
        down["kill"] = time.monotonic() - t0
        server.kill9()
        events.append({"event": "kill -9", "at_s": round(down["kill"], 3)})
        server.start()
        ready_after = await server.wait_ready()
        down["ready"] = time.monotonic() - t0
        events.append({"event": "restarted, ready", "at_s": round(down["ready"], 3), "ready_after_s": round(ready_after, 3)})

    await asyncio.gather(scheduler(), sampler(), *(client(i) for i in range(args.clients)))
    return analyse(args, reqs, events, rss, down, server)


def analyse(args, reqs, events, rss, down, server: Server) -> dict:
    kill, ready = down["kill"], down["ready"]

    def while_down(s: float, e: float) -> bool:
        return kill is not None and ready is not None and e >= kill and s <= ready

    ok = [r for r in reqs if r[2] == 200]
    failed = [r for r in reqs if r[2] != 200]
    failed_down = [r for r in failed if while_down(r[0], r[1])]
    failed_up = [r for r in failed if not while_down(r[0], r[1])]
    swaps = [e for e in events if e["event"].startswith("swap")]
    stale = []
    for e in swaps:
        stale += [r for r in ok if r[0] > e["done_s"] and r[3] is not None and e["version"] and r[3] < e["version"]]
    windows = []
    last_end = max([r[1] for r in reqs] + [args.seconds])
    for w0 in range(0, int(last_end + 29.999) // 30 * 30, 30):
        w1 = w0 + 30
        inw = [r for r in reqs if w0 <= r[1] < w1]
        lat = [(r[1] - r[0]) * 1e3 for r in inw if r[2] == 200]
        rs = [m for t, _, m in rss if w0 <= t < w1 and m is not None]
        windows.append({"window_s": [w0, w1], "successes": len(lat),
                        "failures_up": sum(1 for r in inw if r[2] != 200 and not while_down(r[0], r[1])),
                        "failures_while_down": sum(1 for r in inw if r[2] != 200 and while_down(r[0], r[1])),
                        "p50_ms": round(percentile(lat, 0.5), 1) if lat else None,
                        "p99_ms": round(percentile(lat, 0.99), 1) if lat else None,
                        "rss_mb_max": max(rs) if rs else None,
                        "versions": sorted({r[3] for r in inw if r[3] is not None})})
    lives = []
    for n, pid in enumerate(dict.fromkeys(p for _, p, _ in rss)):
        pts = [(t, m) for t, p, m in rss if p == pid and m is not None]
        if not pts:
            continue
        ready_at = 0.0 if n == 0 else (ready or pts[0][0])  # the first life was ready when the soak began
        warm = [m for t, m in pts if t - ready_at >= args.warmup]
        lives.append({"pid": pid, "from_s": round(pts[0][0], 1), "ready_s": round(ready_at, 1),
                      "to_s": round(pts[-1][0], 1), "rss_mb_first": pts[0][1],
                      "rss_mb_after_warmup": warm[0] if warm else None,
                      "rss_mb_min_after_warmup": min(warm) if warm else None,
                      "rss_mb_max_after_warmup": max(warm) if warm else None,
                      "rss_mb_last": pts[-1][1],
                      "rss_spread_after_warmup": round((max(warm) - min(warm)) / min(warm), 4) if warm else None,
                      "rss_drift_after_warmup": round((pts[-1][1] - warm[0]) / warm[0], 4) if warm else None})
    errors: dict[str, int] = {}
    for r in failed:
        key = f"{'down' if while_down(r[0], r[1]) else 'up'}:{r[2]}"
        errors[key] = errors.get(key, 0) + 1
    all_lat = [(r[1] - r[0]) * 1e3 for r in ok if not while_down(r[0], r[1])]  # waits on the restart left out
    return {
        "preset": args.preset, "clients": args.clients, "seconds": args.seconds, "warmup_s": args.warmup,
        "command": server.cmd, "server_torch_threads": args.threads,
        "requests": len(reqs), "successes": len(ok), "failures_outside_downtime": len(failed_up),
        "failures_while_down": len(failed_down), "errors": errors, "stale_answers": len(stale),
        "downtime_s": round(ready - kill, 3) if kill is not None and ready is not None else None,
        "latency_ms_outside_downtime": {"p50": round(percentile(all_lat, 0.5), 1), "p99": round(percentile(all_lat, 0.99), 1)},
        "events": events, "windows": windows, "rss_lives": lives,
        "rss_samples": [(round(t, 1), p, m) for t, p, m in rss],
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_start": args.load0},
    }


def markdown(res: dict) -> str:
    lines = [
        f"# Soak test — `{res['preset']}` demo site",
        "",
        f"{res['clients']} clients (one asyncio process, a keep-alive connection each) sending `POST /v1/query` for "
        f"{res['seconds']} s to `{' '.join(res['command'][1:4])}` on 127.0.0.1 (torch threads "
        f"{res['server_torch_threads']}); the site is simulated (simulated sensor). Events: "
        + "; ".join(f"{e['event']} at {e.get('done_s', e.get('at_s'))} s"
                    + (f" (v{e['version']}, HTTP {e['status']})" if "version" in e else "") for e in res["events"]) + ".",
        "",
        f"Machine: {res['machine']['cpus']} CPUs, {res['machine']['platform']}; load average at start "
        f"{res['machine']['loadavg_start']} (the machine is shared: latencies include other work).",
        "",
        f"**{res['successes']} of {res['requests']} queries succeeded; {res['failures_outside_downtime']} failed "
        f"outside the downtime; {res['failures_while_down']} failed while the server was down "
        f"({res['downtime_s']} s from kill -9 to ready); {res['stale_answers']} stale answers after a swap.** "
        f"Latency outside the downtime p50 {res['latency_ms_outside_downtime']['p50']} ms, p99 "
        f"{res['latency_ms_outside_downtime']['p99']} ms.",
        "",
        "| window (s) | successes | failures (up) | failures (down) | p50 ms | p99 ms | RSS max MB | map versions |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for w in res["windows"]:
        lines.append(f"| {w['window_s'][0]}–{w['window_s'][1]} | {w['successes']} | {w['failures_up']} | "
                     f"{w['failures_while_down']} | {w['p50_ms']} | {w['p99_ms']} | {w['rss_mb_max']} | "
                     f"{', '.join(map(str, w['versions']))} |")
    lines += ["", "RSS per server process (sampled every second):", "",
              f"| pid | from–to (s) | ready at (s) | first MB | {res['warmup_s']:.0f} s after ready MB | "
              "min–max after that MB | last MB | spread | drift (last vs after warm-up) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for life in res["rss_lives"]:
        spread = life["rss_spread_after_warmup"]
        drift = life["rss_drift_after_warmup"]
        lines.append(f"| {life['pid']} | {life['from_s']}–{life['to_s']} | {life['ready_s']} | {life['rss_mb_first']} | "
                     f"{life['rss_mb_after_warmup']} | {life['rss_mb_min_after_warmup']}–{life['rss_mb_max_after_warmup']} "
                     f"| {life['rss_mb_last']} | {'' if spread is None else f'{spread * 100:.1f} %'} | "
                     f"{'' if drift is None else f'{drift * 100:+.1f} %'} |")
    lines += ["", f"Errors by phase and kind: `{json.dumps(res['errors'])}`.", "",
              "A window's latencies count every success that ended in it: the window of the restart also holds "
              "queries sent while the server was down that connected to the restarting server and waited for it "
              "(hence its p99). The overall latency above leaves those out. RSS of the first process steps up at each "
              "swap (a second map version is loaded while the first still serves) and stays there; spread and drift "
              "are measured "
              f"from {res['warmup_s']:.0f} s after each process was ready.", ""]
    return "\n".join(lines)


async def main_async(args) -> dict:
    from app.demo import build_demo, demo_cache_dir

    work = Path(args.work)
    data = work / "data"
    if args.fresh and data.exists():
        shutil.rmtree(data)
    cache = demo_cache_dir(work / "cache", args.preset, 0)
    demo = build_demo(work / "cache", args.preset, 0)  # built once, reused
    if not (data / "demo" / cache.name).exists():
        shutil.copytree(cache, data / "demo" / cache.name)
    bundle = demo.bundles[0]
    meta = json.loads((bundle / "bundle.json").read_text())
    truth = json.loads((cache / "sim" / "truth.json").read_text())
    bodies = query_bodies(meta["site"], meta["level"], truth, top_k=3)
    server = Server(data, free_port(), args.preset, args.threads, work / "server.log")
    server.start()
    try:
        await server.wait_ready()
        async with httpx.AsyncClient(base_url=server.base, timeout=120) as c:  # each text once: embeddings cached
            for b in {b["goal"]["text"]: b for b in bodies}.values():
                (await c.post("/v1/query", json=b)).raise_for_status()
        return await soak(args, server, bodies, meta["site"], meta["level"], bundle)
    finally:
        server.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny")
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=300)
    p.add_argument("--swap-path-at", type=float, default=60)
    p.add_argument("--swap-upload-at", type=float, default=130)
    p.add_argument("--kill-at", type=float, default=200)
    p.add_argument("--warmup", type=float, default=30, help="seconds of each server life left out of the RSS spread")
    p.add_argument("--threads", type=int, default=1, help="server torch threads")
    p.add_argument("--work", default=str(ROOT / "build" / "soak"))
    p.add_argument("--fresh", action="store_true", help="start from an empty data dir")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args(argv)
    args.load0 = [round(x, 2) for x in os.getloadavg()]
    res = asyncio.run(main_async(args))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"soak_{args.preset}.json").write_text(json.dumps(res, indent=1))
    (out / f"soak_{args.preset}.md").write_text(markdown(res))
    print(markdown(res))
    ok = res["failures_outside_downtime"] == 0 and res["stale_answers"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
