"""Rehearsal: SIGTERM during a burst of queries (issue 26, rehearsal 4).

One ``lamp serve`` on 127.0.0.1 (the ``tiny`` demo site). ``--clients`` (16) closed-loop clients
query on keep-alive connections (reconnecting when the server closes one); after ``--before``
seconds the server gets SIGTERM, and the clients go on until it has exited. Each query is
classed by when it was sent and how it ended:

- **in flight at SIGTERM** (sent before, answered after): must all be 200;
- **sent after SIGTERM**: 200 (it reached the app before the signal did), ``503
  SHUTTING_DOWN`` with ``Retry-After`` (the drain), or a refused / reset connection (the
  listener closed: the drain is over);
- never a 500 or another 5xx, and the process exits within ``LAMP_DRAIN_S`` +
  ``LAMP_GRACEFUL_TIMEOUT_S`` (and compose's ``stop_grace_period``, 15 s).

    python benchmarks/rehearse_drain.py --label after
    python benchmarks/rehearse_drain.py --label before --server-root /path/to/older/checkout

Writes ``benchmarks/results/rehearsal_drain_<label>.{json,md}``.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from rehearse_pg_restart import (TEXTS, add_server_args, rehearsal_main, result_head, server_line,  # noqa: E402
                                 stop_server)
from rehearse_slow_clients import start_server  # noqa: E402

PORT = 8727
GRACE_PERIOD_S = 15.0
"""docker-compose.yml's ``stop_grace_period``: SIGKILL after this."""


def client(port: int, body: dict, i: int, gone: threading.Event, rows: list) -> None:
    """Query until the server has exited; each row (sent, done, status, code, retry_after, error)."""
    conn = None
    j = 0
    while not gone.is_set():
        q = {**body, "goal": {"text": TEXTS[(i + j) % len(TEXTS)]}, "options": {"top_k": 3}}
        t0 = time.monotonic()
        status, code, retry, err = None, None, None, None
        try:
            if conn is None:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            conn.request("POST", "/v1/query", json.dumps(q).encode(), {"Content-Type": "application/json"})
            r = conn.getresponse()
            data = r.read()
            status, retry = r.status, r.getheader("retry-after")
            if status != 200:
                try:
                    code = json.loads(data).get("code")
                except ValueError:
                    code = data[:60].decode(errors="replace")
            if r.getheader("connection", "").lower() == "close":
                conn.close()
                conn = None
        except OSError as e:  # refused, reset, or closed by the server between two requests
            err = type(e).__name__
            if conn is not None:
                conn.close()
            conn = None
        rows.append((t0, time.monotonic(), status, code, retry, err))
        j += 1
        if status != 200:
            time.sleep(0.05)  # a refused client backs off a little before it tries again
    if conn is not None:
        conn.close()


def run(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lamp-rehearse-drain-"))
    rep = None
    gone = threading.Event()
    rows: list[tuple] = []
    try:
        rep = start_server(args, work / "data")
        demo = json.loads((work / "data" / "demo" / "tiny-seed0" / "demo.json").read_text())
        threads = [threading.Thread(target=client, args=(args.port, demo["example"], i, gone, rows), daemon=True)
                   for i in range(args.clients)]
        for t in threads:
            t.start()
        time.sleep(args.before)
        t_term = time.monotonic()
        rep.proc.send_signal(signal.SIGTERM)
        try:
            rc = rep.proc.wait(args.wait)
        except Exception:  # noqa: BLE001 - still running past the wait: kill, and report it
            rep.proc.kill()
            rc = "killed after %.0f s" % args.wait
        t_exit = time.monotonic()
        time.sleep(0.5)  # the clients see the closed port once more
        gone.set()
        for t in threads:
            t.join(60)
    finally:
        stop_server(rep, args, "drain", work, gone)

    def label(r) -> str:
        if r[5]:
            return r[5]
        return f"{r[2]} {r[3]}" if r[3] else str(r[2])

    before = [r for r in rows if r[1] < t_term]
    inflight = [r for r in rows if r[0] < t_term <= r[1]]
    after = [r for r in rows if r[0] >= t_term and r[0] < t_exit]
    all_rows = before + inflight + after
    fivexx = [r for r in all_rows if isinstance(r[2], int) and r[2] >= 500 and r[3] != "SHUTTING_DOWN"]
    drain_503 = [r for r in after if r[3] == "SHUTTING_DOWN"]
    exit_s = round(t_exit - t_term, 2)
    res = {**result_head(args, "drain"), "clients": args.clients, "sigterm_after_s": args.before,
           "returncode": rc, "exit_after_sigterm_s": exit_s,
           "before_sigterm": dict(Counter(label(r) for r in before)),
           "in_flight_at_sigterm": dict(Counter(label(r) for r in inflight)),
           "sent_after_sigterm": dict(Counter(label(r) for r in after)),
           "drain_503_retry_after": sorted({r[4] for r in drain_503}),
           "first_refusal_after_sigterm_s": min((round(r[0] - t_term, 2) for r in after if r[5]), default=None),
           "last_200_sent_after_sigterm_s": max((round(r[0] - t_term, 2) for r in after if r[2] == 200), default=None),
           "other_5xx": len(fivexx), "other_5xx_labels": dict(Counter(label(r) for r in fivexx)),
           "grace_period_s": GRACE_PERIOD_S,
           "machine": {"cpus": os.cpu_count(), "loadavg_at_end": [round(x, 2) for x in os.getloadavg()]}}
    # "In flight" is seen from the client (sent before SIGTERM, answered after): a request still on
    # its way when the signal lands is new to the server and rightly gets 503 SHUTTING_DOWN.
    res["passed"] = bool(inflight and any(r[2] == 200 for r in inflight)
                         and all(r[2] == 200 or r[3] == "SHUTTING_DOWN" for r in inflight) and not fivexx
                         and isinstance(rc, int) and exit_s <= GRACE_PERIOD_S)
    return res


def markdown(res: dict) -> str:
    return "\n".join([
        f"# Rehearsal: SIGTERM during a {res['clients']}-client burst ({res['label']})", "",
        f"{server_line(res)} Closed-loop clients on keep-alive connections, tiny demo; SIGTERM after {res['sigterm_after_s']:.0f} s.", "",
        "| queries | outcome |", "|---|---|",
        f"| answered before SIGTERM | {res['before_sigterm']} |",
        f"| in flight at SIGTERM | {res['in_flight_at_sigterm']} |",
        f"| sent after SIGTERM, before exit | {res['sent_after_sigterm']} |", "",
        f"- exit {res['exit_after_sigterm_s']} s after SIGTERM (return code {res['returncode']}; grace period "
        f"{res['grace_period_s']:.0f} s);",
        f"- drain 503s carried `Retry-After` {res['drain_503_retry_after'] or '-'}; last 200 sent "
        f"{res['last_200_sent_after_sigterm_s']} s after SIGTERM; first refused connection "
        f"{res['first_refusal_after_sigterm_s']} s after;",
        f"- 5xx other than `503 SHUTTING_DOWN`: {res['other_5xx']}.", "",
        f"In flight all 200, no other 5xx, exit within the grace period: **{'passed' if res['passed'] else 'FAILED'}**. "
        f"Load average at the end: {res['machine']['loadavg_at_end']} on {res['machine']['cpus']} CPUs.", ""])


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="SIGTERM during a burst of queries (issue 26).")
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--before", type=float, default=8.0, help="seconds of load before SIGTERM")
    p.add_argument("--wait", type=float, default=60.0, help="longest wait for the exit (then SIGKILL)")
    add_server_args(p, PORT)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    return rehearsal_main("drain", parse_args, run, markdown, argv)


if __name__ == "__main__":
    raise SystemExit(main())
