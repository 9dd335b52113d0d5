"""Rehearsal: slow clients trickling headers while normal clients query (issue 26, rehearsal 3).

One ``lamp serve`` on 127.0.0.1 (the ``tiny`` demo site). Phase 1 (``--seconds``): ``--clients``
normal clients query in a closed loop, each on its own keep-alive connection, plus one client
that opens a new connection for every query; their latencies are the baseline. Phase 2 (as
long): ``--slow`` more connections each send a request line and then one header byte every
``--trickle-s`` seconds, never finishing their headers (a "slowloris"), while the normal
clients go on. Passed when, in phase 2, every normal query is answered 200 and their p99 is
within ``--max-ratio`` (2) of phase 1's.

Reported: per phase and kind of client, queries by status, p50/p99/max latency; how many slow
connections were still open at the end (uvicorn has no time limit on headers: a proxy in front
cuts them, deploy/haproxy.cfg ``timeout http-request``); the server's settings.

    python benchmarks/rehearse_slow_clients.py --label after
    python benchmarks/rehearse_slow_clients.py --label limit100 --env LAMP_LIMIT_CONCURRENCY=100
    python benchmarks/rehearse_slow_clients.py --label before --server-root /path/to/older/checkout

Writes ``benchmarks/results/rehearsal_slow_clients_<label>.{json,md}``.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import selectors
import shutil
import socket
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import app.replicas as replicas  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_replicas import percentile  # noqa: E402
from rehearse_pg_restart import (TEXTS, add_server_args, rehearsal_main, result_head, server_line,  # noqa: E402
                                 stop_server)

PORT = 8726


def start_server(args, data: Path) -> replicas.Replica:
    """``lamp serve`` on ``args.port`` from ``args.server_root`` (an older checkout for a "before")."""
    env = {"LAMP_DEMO_PRESET": "tiny", "LAMP_LOG_LEVEL": "warning"}
    env.update(dict(kv.split("=", 1) for kv in args.env))
    if args.demo_cache is not None and (args.demo_cache / "tiny-seed0" / "demo.json").is_file():
        shutil.copytree(args.demo_cache / "tiny-seed0", data / "demo" / "tiny-seed0")
    replicas.ROOT = args.server_root  # Replica.start runs `python -m app serve` in this directory
    rep = replicas.Replica("server", data, f"sqlite:///{data}/lamp.db", env=env, port=args.port,
                           workers=getattr(args, "workers", 1) or None).start()
    rep.wait_ready(args.ready_timeout)
    if args.demo_cache is not None and not (args.demo_cache / "tiny-seed0").exists():
        shutil.copytree(data / "demo" / "tiny-seed0", args.demo_cache / "tiny-seed0")
    return rep


class Querier:
    """A closed-loop client: each query's (phase, status, seconds); ``fresh``: a new connection each time."""

    def __init__(self, port: int, body: dict, i: int, fresh: bool, phase: list[str], stop: threading.Event):
        self.port, self.body, self.i, self.fresh, self.phase, self.stop = port, body, i, fresh, phase, stop
        self.rows: list[tuple[str, object, float]] = []

    def run(self) -> None:
        conn = None
        j = 0
        while not self.stop.is_set():
            q = {**self.body, "goal": {"text": TEXTS[(self.i + j) % len(TEXTS)]}, "options": {"top_k": 3}}
            data = json.dumps(q).encode()
            ph = self.phase[0]
            t0 = time.perf_counter()
            try:
                if conn is None:
                    conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
                conn.request("POST", "/v1/query", data, {"Content-Type": "application/json"})
                r = conn.getresponse()
                r.read()
                status: object = r.status
                if self.fresh or r.getheader("connection", "").lower() == "close":
                    conn.close()
                    conn = None
            except OSError as e:
                status = type(e).__name__
                if conn is not None:
                    conn.close()
                conn = None
            self.rows.append((ph, status, time.perf_counter() - t0))
            j += 1
        if conn is not None:
            conn.close()


def trickle(port: int, n: int, every: float, stop: threading.Event, out: dict) -> None:
    """``n`` connections that send a request line, then one header byte each ``every`` seconds."""
    sel = selectors.DefaultSelector()
    socks: list[socket.socket] = []
    for k in range(n):
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=10)
            s.sendall(b"POST /v1/query HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow-" + str(k).encode() + b": ")
            s.setblocking(False)
            sel.register(s, selectors.EVENT_READ)
            socks.append(s)
        except OSError as e:
            out["connect_errors"][type(e).__name__] += 1
    out["opened"] = len(socks)
    closed: set[int] = set()
    while not stop.wait(every):
        for key, _ in sel.select(timeout=0):  # the server answered or closed: that connection is done
            s = key.fileobj
            try:
                got = s.recv(4096)
            except OSError:
                got = b""
            out["answered_by_server"][got.split(b"\r\n", 1)[0].decode(errors="replace") or "closed"] += 1
            sel.unregister(s)
            closed.add(id(s))
        for s in socks:
            if id(s) in closed:
                continue
            try:
                s.send(b"a")
                out["bytes_sent"] += 1
            except OSError:
                closed.add(id(s))
                out["answered_by_server"]["send failed"] += 1
    out["still_open_at_end"] = sum(1 for s in socks if id(s) not in closed)
    for s in socks:
        s.close()


def summarise(rows: list[tuple[str, object, float]], phase: str) -> dict:
    mine = [r for r in rows if r[0] == phase]
    ok = [r[2] * 1e3 for r in mine if r[1] == 200]
    return {"total": len(mine), "by_status": dict(Counter(str(r[1]) for r in mine)),
            "p50_ms": percentile(ok, 0.5), "p99_ms": percentile(ok, 0.99), "max_ms": round(max(ok), 2) if ok else None}


def run(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lamp-rehearse-slow-"))
    rep = None
    phase = ["warmup"]  # the first queries after start-up (caches, allocator) are not the baseline
    stop, stop_slow = threading.Event(), threading.Event()
    slow_out = {"connect_errors": Counter(), "answered_by_server": Counter(), "bytes_sent": 0}
    try:
        rep = start_server(args, work / "data")
        demo = json.loads((work / "data" / "demo" / "tiny-seed0" / "demo.json").read_text())
        clients = [Querier(args.port, demo["example"], i, fresh=i == args.clients, phase=phase, stop=stop)
                   for i in range(args.clients + 1)]
        threads = [threading.Thread(target=c.run, daemon=True) for c in clients]
        for t in threads:
            t.start()
        time.sleep(args.warmup)
        phase[0] = "baseline"
        time.sleep(args.seconds)
        phase[0] = "opening"  # the slow connections are opened: counted in neither phase
        slow = threading.Thread(target=trickle, args=(args.port, args.slow, args.trickle_s, stop_slow, slow_out),
                                daemon=True)
        slow.start()
        time.sleep(min(5.0, args.seconds / 3))  # the slow connections are all open before phase 2 counts
        phase[0] = "slow"
        time.sleep(args.seconds)
        phase[0] = "done"
        stop.set()
        for t in threads:
            t.join(60)
        stop_slow.set()
        slow.join(30)
        alive = rep.proc is not None and rep.proc.poll() is None
    finally:
        stop_server(rep, args, "slow", work, stop, stop_slow)
    res: dict = {**result_head(args, "slow_clients"), "clients": args.clients,
                 "slow_connections": args.slow, "trickle_s": args.trickle_s, "seconds": args.seconds, "warmup": args.warmup,
                 "process_alive": alive}
    for kind, pick in (("keep_alive", lambda c: not c.fresh), ("new_connection", lambda c: c.fresh)):
        rows = [r for c in clients if pick(c) for r in c.rows]
        res[kind] = {ph: summarise(rows, ph) for ph in ("baseline", "slow")}
    slow_out = {k: dict(v) if isinstance(v, Counter) else v for k, v in slow_out.items()}
    res["slow"] = slow_out
    base, during = res["keep_alive"]["baseline"], res["keep_alive"]["slow"]
    ratio = (during["p99_ms"] / base["p99_ms"]) if base["p99_ms"] and during["p99_ms"] else None
    all_ok = all(res[k]["slow"]["by_status"] == {"200": res[k]["slow"]["total"]} and res[k]["slow"]["total"] > 0
                 for k in ("keep_alive", "new_connection"))
    res["p99_ratio"] = round(ratio, 2) if ratio else None
    res["passed"] = bool(all_ok and ratio is not None and ratio <= args.max_ratio and alive)
    res["machine"] = {"cpus": os.cpu_count(), "loadavg_at_end": [round(x, 2) for x in os.getloadavg()]}
    return res


def markdown(res: dict) -> str:
    lines = [f"# Rehearsal: {res['slow_connections']} slow clients trickling headers ({res['label']})", "",
             f"{server_line(res)} {res['clients']} keep-alive clients + 1 opening a new connection "
             f"per query, closed loop, tiny demo, {res['warmup']:.0f} s of warm-up, then {res['seconds']:.0f} s per phase; slow connections send one header "
             f"byte every {res['trickle_s']} s and never finish.", "",
             "| clients | phase | queries | by status | p50 ms | p99 ms | max ms |", "|---|---|---|---|---|---|---|"]
    for kind in ("keep_alive", "new_connection"):
        for ph in ("baseline", "slow"):
            s = res[kind][ph]
            lines.append(f"| {kind} | {ph} | {s['total']} | {s['by_status']} | {s['p50_ms']} | {s['p99_ms']} | "
                         f"{s['max_ms']} |")
    sl = res["slow"]
    lines += ["", f"Slow connections: {sl.get('opened')} opened (connect errors {sl['connect_errors'] or 'none'}), "
              f"{sl.get('still_open_at_end')} still open at the end; answered or closed by the server: "
              f"{sl['answered_by_server'] or 'none'}.", "",
              f"p99 during / baseline (keep-alive clients): **{res['p99_ratio']}** (pass: <= 2 and every query 200): "
              f"**{'passed' if res['passed'] else 'FAILED'}**. Load average at the end: "
              f"{res['machine']['loadavg_at_end']} on {res['machine']['cpus']} CPUs.", ""]
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="Slow clients trickling headers beside normal clients (issue 26).")
    p.add_argument("--clients", type=int, default=4, help="keep-alive normal clients (plus one on new connections)")
    p.add_argument("--slow", type=int, default=200)
    p.add_argument("--trickle-s", type=float, default=1.0)
    p.add_argument("--seconds", type=float, default=20.0, help="length of each phase")
    p.add_argument("--max-ratio", type=float, default=2.0)
    p.add_argument("--warmup", type=float, default=5.0, help="seconds of queries before the baseline counts")
    add_server_args(p, PORT)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    return rehearsal_main("slow_clients", parse_args, run, markdown, argv)


if __name__ == "__main__":
    raise SystemExit(main())
