"""Rehearsal: a map update uploaded through the admin API while 16 clients query (issue 27, "Live").

One ``lamp serve`` on 127.0.0.1 with its default worker count (one per core: 2 on this machine),
serving the ``tiny`` demo site (simulated sensor). The update is a second drive of the same site
after objects were moved, removed and added (``lamp sim --scenario change``: the simulator's
scenario for the demo's preset and seed, the whole site revisited). ``--clients`` (16) closed-loop
clients query on keep-alive connections (the moved objects' phrasings and a few others); after
``--before`` seconds the drive is uploaded (``POST /v1/admin/maps/{site}/{level}/updates``, a
``.tar.gz``), and the load goes on ``--after`` seconds past the answer. A poller reads ``/healthz``
on new connections (each lands on whichever worker accepts it) to see when each worker serves the
new version.

The swap rules (docs/api.md, docs/scale-out.md): the worker that ran the update serves the new
version when it answers; the others load it within ``LAMP_SYNC_INTERVAL_S`` (0.5 s for workers) plus
the load; a worker never goes back to an older version. So:

- **errors**: every query answered 200 (no 5xx; nothing else is expected under this load);
- **acknowledged**: the upload answers 200 with version + 1 and its lineage;
- **propagation**: every worker reports the new version within ``--allowance`` (15 s, the
  multi-worker test's) of the acknowledgement;
- **no stale answers**: no query sent after every worker reported the new version is answered by
  the old one (queries sent between the acknowledgement and that moment may be, on a worker that
  had not synced yet: counted and reported);
- **listings**: ``GET /v1/admin/maps/{site}/{level}`` and ``GET /v1/sites/{site}`` name the new
  version on every worker (asked until both slots answered). The viewer has no HTTP listing: it
  reads the registry of worker 0, whose version ``/healthz`` shows, and redraws on a swap
  (tests/web/test_viewer.py ``test_refresh_sites_redraws_replaced_level``).

Also reported (not a pass criterion; the method's accuracy is ``bench_update.py``'s): where the
moved objects' queries went before and after the swap (within the success radius of the new or the
old place).

    python benchmarks/rehearse_live_update.py --label tiny

Writes ``benchmarks/results/rehearsal_live_update_<label>.{json,md}``.
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import os
import shutil
import sys
import tarfile
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_replicas import percentile  # noqa: E402
from rehearse_pg_restart import (KEY, TEXTS, add_server_args, rehearsal_main, result_head,  # noqa: E402
                                 server_line, stop_server)
from rehearse_slow_clients import start_server  # noqa: E402
from app.replicas import free_port  # noqa: E402

PORT = 8728
SYNC_INTERVAL_S = 0.5
"""``app.workers.WORKER_SYNC_INTERVAL_S``: the workers' sync interval when none is set."""


def scenario_drive(args, work: Path) -> tuple[Path, dict]:
    """The change scenario of the demo's preset and seed: ``(update capture dir, scenario.json)``."""
    # late: the simulator (torch, the text encoder) is loaded into the load generator only here, once,
    # to write the drive; the measured part of the run keeps a light client process.
    from lamp_core.sim.scenario import ScenarioConfig, write_scenario

    cache = args.scenario_cache / f"{args.preset}-seed0-{args.scenario}" if args.scenario_cache else None
    if cache is not None and (cache / "scenario.json").is_file():
        sc = cache
    else:
        sc = write_scenario(work / "scenario", args.preset, 0, args.scenario,
                            scenario=ScenarioConfig(kind=args.scenario, **json.loads(args.scenario_config)))
        if cache is not None:
            shutil.copytree(sc, cache)
    return sc / "update", json.loads((sc / "scenario.json").read_text())


def archive(capture: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(capture, arcname="capture")
    return buf.getvalue()


def request(port: int, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
            timeout: float = 60.0) -> tuple[int, dict]:
    """One request on a new connection (the kernel picks the worker)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request(method, path, body, headers or {})
        r = conn.getresponse()
        data = r.read()
        try:
            return r.status, json.loads(data)
        except ValueError:
            return r.status, {"raw": data[:200].decode(errors="replace")}
    finally:
        conn.close()


def client(port: int, base: dict, texts: list[str], i: int, stop: threading.Event, rows: list) -> None:
    """Closed loop on one keep-alive connection; rows (sent, done, status, code, map_version, text, goal xy)."""
    conn = None
    j = 0
    while not stop.is_set():
        text = texts[(i + j) % len(texts)]
        q = {**base, "goal": {"text": text}, "options": {"top_k": 3}}
        t0 = time.monotonic()
        status, code, version, goal = None, None, None, None
        try:
            if conn is None:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
            conn.request("POST", "/v1/query", json.dumps(q).encode(), {"Content-Type": "application/json"})
            r = conn.getresponse()
            d = json.loads(r.read() or b"null")
            status = r.status
            if status == 200:
                version = d.get("map_version")
                p = d["goal"]["pose"]["position"]
                goal = (p["x"], p["y"])
            else:
                code = d.get("code") if isinstance(d, dict) else None
            if r.getheader("connection", "").lower() == "close":
                conn.close()
                conn = None
        except (OSError, ValueError) as e:
            code = type(e).__name__
            if conn is not None:
                conn.close()
            conn = None
        rows.append((t0, time.monotonic(), status, code, version, text, goal))
        j += 1


def poll_health(port: int, site: str, level: str, stop: threading.Event, seen: list, every: float) -> None:
    """``/healthz`` on new connections: (time answered, slot, pid, served version of the level)."""
    while not stop.is_set():
        try:
            status, h = request(port, "GET", "/healthz", timeout=30)
            if status == 200:
                v = next((m["version"] for m in h.get("maps", []) if m["site_id"] == site and m["level_name"] == level),
                         None)
                seen.append((time.monotonic(), h["worker"]["slot"], h["replica"], v))
        except OSError:
            pass
        stop.wait(every)


def ask_many(port: int, path: str, headers: dict, pick, tries: int) -> dict:
    """``path`` asked ``tries`` times on new connections (the kernel spreads them over the workers):
    ``{"answers": {"<status> <pick(answer)>": count}}``."""
    got: Counter = Counter()
    for _ in range(tries):
        status, body = request(port, "GET", path, headers=headers)
        got[f"{status} {pick(body) if status == 200 else body.get('code')}"] += 1
    return {"answers": dict(got)}


def run(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lamp-rehearse-live-update-"))
    rep = None
    stop, stop_poll = threading.Event(), threading.Event()
    rows: list[tuple] = []
    health: list[tuple] = []
    admin = {"Authorization": f"Bearer {KEY}"}
    try:
        drive, scenario = scenario_drive(args, work)
        radius = float(json.loads((drive / "truth.json").read_text())["success_radius_m"])
        args.env = [*args.env, f"LAMP_ADMIN_KEYS={KEY}"]
        t_start = time.monotonic()
        rep = start_server(args, work / "data")
        ready_s = time.monotonic() - t_start
        demo = json.loads((work / "data" / "demo" / f"{args.preset}-seed0" / "demo.json").read_text())
        base = demo["example"]
        site, level = base["site_id"], base["start"]["level_name"]
        status, h = request(args.port, "GET", "/healthz")
        workers = h["worker"]["workers"]
        status, before = request(args.port, "GET", f"/v1/admin/maps/{site}/{level}", headers=admin)
        v0 = before["version"]
        moved = scenario["changes"]["moved"]
        texts = [q for o in moved for q in o["queries"][:2]] + TEXTS
        body = archive(drive)

        poller = threading.Thread(target=poll_health, args=(args.port, site, level, stop_poll, health, args.poll_s),
                                  daemon=True)
        poller.start()
        threads = [threading.Thread(target=client, args=(args.port, base, texts, i, stop, rows), daemon=True)
                   for i in range(args.clients)]
        for t in threads:
            t.start()
        time.sleep(args.before)
        t_post = time.monotonic()
        qs = f"?min_steps={args.min_steps}&epochs={args.epochs}" if args.min_steps else ""
        up_status, up = request(args.port, "POST", f"/v1/admin/maps/{site}/{level}/updates{qs}", body,
                                {**admin, "Content-Type": "application/gzip"}, timeout=args.update_timeout)
        t_ack = time.monotonic()
        v1 = up.get("version") if up_status == 200 else None
        deadline = t_ack + args.allowance + args.after
        while time.monotonic() < deadline:  # the load goes on; stop early once every worker is past the allowance
            time.sleep(0.2)
            if time.monotonic() > t_ack + args.after and _all_new_at(health, workers, v1) is not None:
                break
        stop.set()
        for t in threads:
            t.join(120)
        stop_poll.set()
        poller.join(60)
        t_end = time.monotonic()
        level_get = ask_many(args.port, f"/v1/admin/maps/{site}/{level}", admin, lambda b: f"v{b['version']}",
                             args.listing_tries)
        site_get = ask_many(args.port, f"/v1/sites/{site}", {},
                            lambda b: ",".join(f"{lv['level_name']}=v{lv['bundle_version']}" for lv in b["levels"]),
                            args.listing_tries)
        final_health = _health_by_slot(args.port, site, level, workers)
        alive = rep.proc is not None and rep.proc.poll() is None
    finally:
        stop_server(rep, args, "live-update", work, stop, stop_poll)

    t_all_new = _all_new_at(health, workers, v1)
    res: dict = {**result_head(args, "live_update"), "preset": args.preset, "scenario": args.scenario, "scenario_config": json.loads(args.scenario_config),
                 "workers": workers, "clients": args.clients, "ready_s": round(ready_s, 1),
                 "update_after_s": args.before, "after_s": args.after, "allowance_s": args.allowance,
                 "sync_interval_s": SYNC_INTERVAL_S, "process_alive": alive,
                 "upload": {"status": up_status, "version_before": v0, "version": v1, "seconds": round(t_ack - t_post, 2),
                            "code": up.get("code") if up_status != 200 else None,
                            "lineage_parent_version": (up.get("lineage") or {}).get("parent", {}).get("version"),
                            "bytes": len(body), "min_steps": args.min_steps or None, "epochs": args.epochs if args.min_steps else None}}

    def rel(t: float | None) -> float | None:
        return None if t is None else round(t - t_ack, 2)

    def label(r) -> str:
        return str(r[2]) if r[2] == 200 else f"{r[2]} {r[3]}"

    phases = {"before_upload": [r for r in rows if r[0] < t_post],
              "during_update": [r for r in rows if t_post <= r[0] < t_ack],
              "after_ack": [r for r in rows if r[0] >= t_ack]}
    res["queries"] = {ph: {"total": len(rs), "by_status": dict(Counter(label(r) for r in rs)),
                           "by_version": dict(Counter(f"v{r[4]}" for r in rs if r[2] == 200)),
                           "p50_ms": percentile([1e3 * (r[1] - r[0]) for r in rs if r[2] == 200], 0.5),
                           "p99_ms": percentile([1e3 * (r[1] - r[0]) for r in rs if r[2] == 200], 0.99)}
                      for ph, rs in phases.items()}
    errors = [r for r in rows if r[2] != 200]
    old_after_ack = [r for r in phases["after_ack"] if r[2] == 200 and r[4] != v1]
    stale = [r for r in old_after_ack if t_all_new is not None and r[0] >= t_all_new]
    first_new = {s: rel(min((t for t, sl, _, v in health if sl == s and v == v1), default=None)) for s in range(workers)}
    res["swap"] = {"first_new_answer_s": rel(min((r[1] for r in rows if r[2] == 200 and r[4] == v1), default=None)),
                   "worker_first_reported_new_s": first_new, "all_workers_new_s": rel(t_all_new),
                   "old_answers_sent_after_ack": len(old_after_ack),
                   "last_old_answer_sent_s": rel(max((r[0] for r in old_after_ack), default=None)),
                   "stale_answers": len(stale), "health_polls": len(health),
                   "health_versions_by_slot": {s: _runs([v for _, sl, _, v in health if sl == s]) for s in range(workers)},
                   "went_back": {s: _went_back([v for _, sl, _, v in health if sl == s]) for s in range(workers)}}
    res["listings"] = {"level_get": level_get, "site_get": site_get, "healthz_by_slot": final_health}
    res["moved_objects"] = _moved(rows, moved, v0, v1, radius)
    res["machine"] = {"cpus": os.cpu_count(), "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
                      "seconds": round(t_end - t_start, 1)}
    want_level = {f"200 v{v1}": args.listing_tries}
    want_site = {f"200 {level}=v{v1}": args.listing_tries}
    res["checks"] = {
        "no_errors": not errors and bool(rows),
        "acknowledged": up_status == 200 and v1 == v0 + 1 and res["upload"]["lineage_parent_version"] == v0,
        "propagated_within_allowance": t_all_new is not None and t_all_new - t_ack <= args.allowance,
        "no_stale_answers": t_all_new is not None and not stale,
        "never_went_back": not any(res["swap"]["went_back"].values()),
        "listings_new_version": (level_get["answers"] == want_level and site_get["answers"] == want_site
                                 and all(v["version"] == v1 for v in final_health.values()) and len(final_health) == workers),
        "process_alive": alive}
    res["passed"] = all(res["checks"].values())
    return res


def _all_new_at(health: list, workers: int, v1) -> float | None:
    """When every worker had reported ``v1`` in ``/healthz`` (the latest of their first reports)."""
    if v1 is None:
        return None
    firsts = [min((t for t, sl, _, v in health if sl == s and v == v1), default=None) for s in range(workers)]
    return None if any(f is None for f in firsts) else max(firsts)


def _runs(versions: list) -> list:
    """``[[version, count], ...]`` in the order seen."""
    out: list = []
    for v in versions:
        if out and out[-1][0] == v:
            out[-1][1] += 1
        else:
            out.append([v, 1])
    return out


def _went_back(versions: list) -> bool:
    vs = [v for v in versions if v is not None]
    return any(b < a for a, b in zip(vs, vs[1:]))


def _health_by_slot(port: int, site: str, level: str, workers: int, tries: int = 200) -> dict:
    """``{slot: {"version", "viewer"}}`` from ``/healthz`` of each slot (new connections until every
    slot answered): the level's version in its registry, and whether it runs the viewer (which lists
    that registry's versions)."""
    got: dict = {}
    for _ in range(tries):
        status, h = request(port, "GET", "/healthz", timeout=30)
        if status == 200:
            got[h["worker"]["slot"]] = {"version": next((m["version"] for m in h["maps"] if m["site_id"] == site
                                                         and m["level_name"] == level), None), "viewer": h["viewer"]}
        if len(got) == workers:
            break
    return dict(sorted(got.items()))


def _moved(rows: list, moved: list[dict], v0, v1, R: float) -> dict:
    """Where the moved objects' queries went, by the version that answered."""
    out: dict = {"success_radius_m": R, "objects": [o["name"] for o in moved]}
    by_text = {q: o for o in moved for q in o["queries"][:2]}
    for v in (v0, v1):
        g = [(by_text[r[5]], r[6]) for r in rows if r[2] == 200 and r[4] == v and r[5] in by_text]
        new = [np.linalg.norm(np.asarray(xy) - np.asarray(o["to"][:2])) <= R for o, xy in g]
        old = [np.linalg.norm(np.asarray(xy) - np.asarray(o["from"][:2])) <= R for o, xy in g]
        out[f"v{v}"] = {"answers": len(g), "at_new_place": round(float(np.mean(new)), 3) if g else None,
                        "at_old_place": round(float(np.mean(old)), 3) if g else None}
    return out


def markdown(res: dict) -> str:
    up, sw, q, c = res["upload"], res["swap"], res["queries"], res["checks"]
    lines = [f"# Rehearsal: a map update under a {res['clients']}-client load ({res['label']})", "",
             f"{server_line(res)} Default `lamp serve` ({res['workers']} workers), the {res['preset']} demo site "
             f"(simulated sensor), {res['clients']} closed-loop clients on keep-alive connections, loopback; the "
             f"update: `lamp sim --scenario {res['scenario']}` {res['scenario_config']} (preset {res['preset']}, seed 0), "
             f"uploaded {res['update_after_s']:.0f} s into the load (`POST /v1/admin/maps/{{site}}/{{level}}/updates`, "
             f"{up['bytes'] / 1e6:.2f} MB .tar.gz" + (f", `min_steps={up['min_steps']}&epochs={up['epochs']}`" if up["min_steps"] else ", the update's defaults") + ").", "",
             f"- Upload: {up['status']} after {up['seconds']} s, v{up['version_before']} → v{up['version']} "
             f"(lineage parent v{up['lineage_parent_version']}).",
             f"- Swap (seconds after the upload's answer): first new answer {sw['first_new_answer_s']}, each worker "
             f"reported the new version in `/healthz` at {sw['worker_first_reported_new_s']}, all at "
             f"{sw['all_workers_new_s']} (allowance {res['allowance_s']:.0f} s; sync interval {res['sync_interval_s']} s). "
             f"Old-version answers sent after the answer: {sw['old_answers_sent_after_ack']} (last sent at "
             f"{sw['last_old_answer_sent_s']} s); **stale** (sent after every worker served the new version): "
             f"**{sw['stale_answers']}**. `/healthz` versions per slot, in order: {sw['health_versions_by_slot']}.", "",
             "| queries sent | total | by status | by version | p50 ms | p99 ms |", "|---|---|---|---|---|---|"]
    for ph, s in q.items():
        lines.append(f"| {ph.replace('_', ' ')} | {s['total']} | {s['by_status']} | {s['by_version']} | "
                     f"{s['p50_ms']} | {s['p99_ms']} |")
    ls = res["listings"]
    mv = res["moved_objects"]
    lines += ["", f"Listings after the load (new connections, so every worker answers some): "
              f"`GET /v1/admin/maps/{{site}}/{{level}}` {ls['level_get']['answers']}, `GET /v1/sites/{{site}}` "
              f"{ls['site_get']['answers']}; `/healthz` by slot {ls['healthz_by_slot']}.",
              f"Moved objects ({', '.join(mv['objects'])}; within {mv['success_radius_m']} m): "
              + "; ".join(f"{k}: {v['answers']} answers, {v['at_new_place']} at the new place, {v['at_old_place']} "
                          f"at the old" for k, v in mv.items() if k.startswith("v")) + ".", "",
              "| check | |", "|---|---|"] + [f"| {k.replace('_', ' ')} | {'yes' if v else '**no**'} |" for k, v in c.items()]
    lines += ["", f"**{'passed' if res['passed'] else 'FAILED'}**. {res['machine']['seconds']} s in all (ready after "
              f"{res['ready_s']} s); load average at the end {res['machine']['loadavg_at_end']} on "
              f"{res['machine']['cpus']} CPUs.", ""]
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="A map update through the admin API under query load (issue 27).")
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--before", type=float, default=8.0, help="seconds of load before the upload")
    p.add_argument("--after", type=float, default=10.0, help="seconds of load after the upload's answer")
    p.add_argument("--allowance", type=float, default=15.0,
                   help="longest wait after the answer for every worker to serve the new version")
    p.add_argument("--poll-s", type=float, default=0.1, help="seconds between two /healthz polls")
    p.add_argument("--preset", default="tiny", help="the demo preset (LAMP_DEMO_PRESET) and the scenario's")
    p.add_argument("--scenario", default="change", choices=("change", "extend"))
    p.add_argument("--scenario-config", default='{"revisit_fraction": 1.0}',
                   help="ScenarioConfig fields, JSON (tiny: revisit the whole site, or nothing changes in view)")
    p.add_argument("--scenario-cache", type=Path, help="keep / reuse the written scenario here")
    p.add_argument("--min-steps", type=int, default=0, help="the upload's min_steps (0: the update's defaults)")
    p.add_argument("--epochs", type=int, default=1, help="the upload's epochs, with --min-steps")
    p.add_argument("--update-timeout", type=float, default=900.0)
    p.add_argument("--listing-tries", type=int, default=12)
    p.add_argument("--viewer", action="store_true", help="run the 3D viewer (in worker 0, on a free port)")
    add_server_args(p, PORT, workers=None)
    args = p.parse_args(argv)
    args.env = [*args.env, f"LAMP_DEMO_PRESET={args.preset}"]
    if args.viewer:
        args.env += ["LAMP_VIEWER=1", f"LAMP_VIEWER_PORT={free_port()}"]
    return args


def main(argv: list[str] | None = None) -> int:
    return rehearsal_main("live_update", parse_args, run, markdown, argv)


if __name__ == "__main__":
    raise SystemExit(main())
