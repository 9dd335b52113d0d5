"""Resident memory of ``lamp serve`` when ready: RSS, PSS and USS per process, 1 or N workers.

Starts ``python -m app serve`` (from ``--server-root``) on 127.0.0.1 with a fresh data dir whose
demo cache holds ``--bundle`` (so the service serves it as the ``small`` demo site, exactly as
after a first start that built it), waits for ``/readyz`` and, with several workers, until
every worker serves the map, sends ``--queries`` goal queries (so every process has embedded
text and planned), then reads ``/proc/<pid>/smaps_rollup`` of the server's process tree:

- **RSS**: resident pages, shared ones counted in every process that maps them;
- **PSS**: each shared page divided among the processes that map it (the honest sum);
- **USS**: private pages only (what killing that process would free).

Writes ``benchmarks/results/memory_<name>.json`` and ``.md``.

    python benchmarks/bench_memory.py --bundle B --truth T --workers 1,2 --name small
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
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_service import ADMIN_KEY, stop_server, free_port, process_tree, wait_all_workers, wait_ready  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def smaps(pid: int) -> dict[str, float] | None:
    """``{rss, pss, uss}`` MB of one process (``smaps_rollup``), or None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    kb: dict[str, int] = {}
    for line in text.splitlines()[1:]:
        k, _, v = line.partition(":")
        if v.strip().endswith("kB"):
            kb[k.strip()] = int(v.split()[0])
    return {"rss_mb": round(kb.get("Rss", 0) / 1024, 1), "pss_mb": round(kb.get("Pss", 0) / 1024, 1),
            "uss_mb": round((kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)) / 1024, 1)}


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:160]
    except OSError:
        return ""


def tree_memory(root_pid: int) -> dict:
    procs = []
    for p in process_tree(root_pid):
        m = smaps(p)
        if m is not None:
            procs.append({"pid": p, "cmd": cmdline(p), **m})
    total = {k: round(sum(p[k] for p in procs), 1) for k in ("rss_mb", "pss_mb", "uss_mb")}
    return {"processes": procs, "total": total}


def seed_demo(data_dir: Path, bundle: Path, truth: Path, preset: str, seed: int) -> None:
    """A demo cache (``<data>/demo/<preset>-seed<seed>``) holding ``bundle``: the service imports
    it on its first start instead of simulating and training."""
    sys.path.insert(0, str(ROOT))
    meta = json.loads((bundle / "bundle.json").read_text())
    cache = data_dir / "demo" / f"{preset}-seed{seed}"
    shutil.copytree(bundle, cache / "bundles" / meta["level"])
    (cache / "sim").mkdir(parents=True)
    shutil.copy(truth, cache / "sim" / "truth.json")
    t = json.loads(truth.read_text())
    text = next((q for o in t.get("objects", []) for q in (o.get("queries") or [])[:1]), "a red door")
    s = (list(t.get("starts") or [[0, 0, 0, 0]])[0] + [0.0] * 4)[:4]
    example = {"site_id": meta["site"], "goal": {"text": text},
               "start": {"level_name": meta["level"], "position": {"x": s[0], "y": s[1], "z": s[2]}, "yaw": s[3]},
               "options": {"top_k": 3}}
    (cache / "demo.json").write_text(json.dumps({"preset": preset, "seed": seed, "site_id": meta["site"],
                                                 "bundles": [f"bundles/{meta['level']}"], "example": example,
                                                 "simulated": True}))


def measure(args, given: int, viewer: bool) -> dict:
    """One server start with ``given`` workers (0: the server's default count)."""
    workers = given
    work = Path(tempfile.mkdtemp(prefix="lamp-mem-", dir=args.tmp))
    data_dir = work / "data"
    seed_demo(data_dir, args.bundle.resolve(), args.truth.resolve(), args.preset, 0)
    port = args.port or free_port()
    base = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
    env.update(LAMP_DATA_DIR=str(data_dir), LAMP_DEMO_PRESET=args.preset, LAMP_DEMO_SEED="0",
               LAMP_VIEWER="1" if viewer else "0", LAMP_LOG_LEVEL="warning", LAMP_ADMIN_KEYS=ADMIN_KEY,
               LAMP_VIEWER_PORT=str(args.viewer_port), PYTHONPATH=str(args.server_root))
    if given:
        env["LAMP_WORKERS"] = str(given)
    for kv in args.server_env:
        k, _, v = kv.partition("=")
        env[k] = v
    truth = json.loads(args.truth.read_text())
    meta = json.loads((args.bundle / "bundle.json").read_text())
    texts = [q for o in truth.get("objects", []) for q in (o.get("queries") or [])[:1]]
    starts = truth.get("starts") or []
    log = open(work / "server.log", "w")
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port)],
                            cwd=args.server_root, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_ready(base, proc, args.ready_timeout)
        workers = int((httpx.get(f"{base}/healthz", timeout=30).json().get("worker") or {}).get("workers") or 1)
        if workers > 1:
            wait_all_workers(base, meta["site"], meta["level"], workers, args.ready_timeout)
        ready_s = time.monotonic() - t0
        ok = 0
        with httpx.Client(base_url=base, timeout=120) as c:
            for i in range(args.queries):
                s = starts[i % len(starts)]
                body = {"site_id": meta["site"], "goal": {"text": texts[i % len(texts)]},
                        "start": {"level_name": meta["level"], "position": {"x": s[0], "y": s[1], "z": s[2]},
                                  "yaw": s[3]}}
                # a new connection each time: with several workers the kernel spreads them
                r = httpx.post(f"{base}/v1/query", json=body, timeout=120) if workers > 1 else c.post("/v1/query",
                                                                                                   json=body)
                ok += r.status_code == 200
        time.sleep(1.0)
        mem = tree_memory(proc.pid)
        health = httpx.get(f"{base}/healthz", timeout=30).json()
    finally:
        stop_server(proc)
        log.close()
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return {"workers": workers, "workers_setting": given or "default", "viewer": viewer, "ready_s": round(ready_s, 1),
            "queries_ok": ok, "queries": args.queries, "memory": mem,
            "healthz_memory": health.get("memory"), "healthz_worker": health.get("worker")}


def markdown(res: dict) -> str:
    lines = [f"# Server memory when ready — `{res['name']}`", "",
             f"`python -m app serve` from `{res['server_root']}` (git {res['git']}), the bundle `{res['bundle']}` served "
             f"as the `{res['preset']}` demo site; {res['runs'][0]['queries']} goal queries answered before the "
             f"reading. Memory from `/proc/<pid>/smaps_rollup` of the server's process tree (RSS counts shared pages "
             f"in each process, PSS divides them, USS is private). Machine: {res['machine']}.", "",
             "| workers (given) | viewer | processes | RSS total MB | PSS total MB | USS total MB | largest process RSS MB "
             "| ready s |", "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in res["runs"]:
        procs = r["memory"]["processes"]
        tot = r["memory"]["total"]
        lines.append(f"| {r['workers']} ({r['workers_setting']}) | {'on' if r['viewer'] else 'off'} | {len(procs)} | {tot['rss_mb']} | "
                     f"{tot['pss_mb']} | {tot['uss_mb']} | {max(p['rss_mb'] for p in procs)} | {r['ready_s']} |")
    lines += ["", "Per process (RSS / PSS / USS MB):", ""]
    for r in res["runs"]:
        lines.append(f"- {r['workers']} worker(s), viewer {'on' if r['viewer'] else 'off'}: " + "; ".join(
            f"pid {p['pid']} `{p['cmd'][-60:]}` {p['rss_mb']} / {p['pss_mb']} / {p['uss_mb']}"
            for p in r["memory"]["processes"]))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--truth", type=Path, required=True)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--name", default="small")
    ap.add_argument("--workers", default="1", help="comma list; 0 = the server's default worker count")
    ap.add_argument("--viewer", default="0", help="comma list of 0/1")
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--server-root", type=Path, default=ROOT)
    ap.add_argument("--server-env", action="append", default=[], metavar="K=V")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--viewer-port", type=int, default=8725)
    ap.add_argument("--ready-timeout", type=float, default=900.0)
    ap.add_argument("--tmp", default=None, help="where the throw-away data dirs go")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--commit", default=None, help="the commit --server-root holds (when it is no git checkout)")
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    runs = []
    for v in (int(x) for x in args.viewer.split(",")):
        for w in (int(x) for x in args.workers.split(",")):
            r = measure(args, w, bool(v))
            print(f"bench: workers {r['workers']} viewer {v}: total {r['memory']['total']} "
                  f"({len(r['memory']['processes'])} processes), ready {r['ready_s']} s", flush=True)
            runs.append(r)
    git = subprocess.run(["git", "-C", str(args.server_root), "describe", "--always", "--dirty"], capture_output=True,
                         text=True).stdout.strip() or args.commit or "?"
    res = {"name": args.name, "bundle": str(args.bundle), "preset": args.preset, "server_root": str(args.server_root),
           "git": git, "runs": runs,
           "machine": f"{os.cpu_count()} CPUs, {platform.platform()}, load average {os.getloadavg()[0]:.2f} at the end"}
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"memory_{args.name}.json").write_text(json.dumps(res, indent=2))
    (args.out_dir / f"memory_{args.name}.md").write_text(markdown(res))
    print(f"bench: wrote {args.out_dir / f'memory_{args.name}.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
