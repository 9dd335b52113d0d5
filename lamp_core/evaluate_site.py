"""Cross-level evaluation of a multi-floor site against simulator ground truth (the ``building`` preset).

Every object of every level is asked for (its query phrasings, which differ from what the
simulated sensor saw) from start poses on **every** level. A query is

* **level-correct** when the goal is on a level that holds an object of that kind (kinds on
  two floors have two right levels);
* a **success** when it is level-correct and the goal is within ``R`` (the truth's
  ``success_radius_m``) of that kind's object on the goal's level;
* **same-level** when the start level holds the kind, **cross-level** otherwise.

Route length: ``l`` is the answer's route cost (metres driven on every leg plus the
transitions' costs, a lift ride's seconds at the site's ``robot_speed_mps``); ``l*`` is the
free-space optimum: on one level the shortest obstacle-free path to the success disc
(:func:`lamp_core.sim.free_space_distance`), across levels the best over the lifts (and
stairs when allowed) of free space to the door, the ride, and free space from the arrival door
to the disc. ``SPL = S · l* / max(l, l*)``; ``route_ratio = l / l*`` over successes.

Latency is measured in a pass of its own (interleaving methods distorts timings on a loaded
machine): the site query (every level scored, joined-graph route, the goal level's search)
against the goal level's own single-level query from a start on that level, same goals.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .config import require_int
from .geometry import camera_quat_from_yaw


@dataclass(frozen=True)
class SiteEvalConfig:
    queries_per_object: int = 2
    """Query phrasings asked per object (the truth's ``queries``, in order)."""
    starts_per_level: int = 2
    """Start poses used on each level (the level truth's ``starts``, in order)."""
    allow_stairs: bool = False
    """The queries' ``allow_stairs`` (and what ``l*`` may use)."""
    latency_queries: int = 30
    """Queries timed in the latency pass (0: no latency pass)."""

    def __post_init__(self) -> None:
        require_int(self, "queries_per_object", "starts_per_level")
        require_int(self, "latency_queries", lo=0)


def _start_pose(s) -> np.ndarray:
    x, y, z, yaw = (list(s) + [0.0] * 4)[:4]
    return np.concatenate([[x, y, z], camera_quat_from_yaw(float(yaw))])


def optimal_length(site, level_truths: dict[str, dict], start_level: str, start_xy, target_level: str, target_xy,
                   radius: float, allow_stairs: bool) -> float:
    """``l*``: the free-space shortest route from the start to the disc of ``radius`` around the
    target, through the site's transitions when the levels differ (metres; a ride costs its
    joined-graph edge)."""
    from .sim import free_space_distance

    if start_level == target_level:
        return free_space_distance(level_truths[start_level], start_xy, target_xy, radius)
    J = site.joined
    # Best cost to every portal from the start: free space to each portal on the start level, then
    # portal-to-portal transitions (few portals: Bellman-Ford over them is exact and cheap).
    P = len(J.portals)
    cost = np.full(P, math.inf)
    for i, p in enumerate(J.portals):
        if p.level == start_level:
            cost[i] = free_space_distance(level_truths[p.level], start_xy, p.pose.xy, 0.0)
    edges = [(a - J.portal_base, b - J.portal_base, w) for a, b, w, t, _ in J.transition_edges
             if t != "stairs" or allow_stairs]
    # Walking between two portals of one level (e.g. lift -> stairs on an intermediate floor).
    for i, p in enumerate(J.portals):
        for j, q in enumerate(J.portals):
            if i < j and p.level == q.level and p.level != start_level:
                edges.append((i, j, free_space_distance(level_truths[p.level], p.pose.xy, q.pose.xy, 0.0)))
    for _ in range(P):
        changed = False
        for a, b, w in edges:
            for u, v in ((a, b), (b, a)):
                if cost[u] + w < cost[v] - 1e-9:
                    cost[v] = cost[u] + w
                    changed = True
        if not changed:
            break
    best = math.inf
    for i, p in enumerate(J.portals):
        if p.level == target_level and math.isfinite(cost[i]):
            best = min(best, cost[i] + free_space_distance(level_truths[p.level], p.pose.xy, target_xy, radius))
    return best


def _summary(rows: list[dict]) -> dict[str, Any]:
    n = len(rows)
    if n == 0:
        return {"n": 0}
    succ = [r for r in rows if r["success"]]
    return {"n": n, "level_correct": float(np.mean([r["level_correct"] for r in rows])),
            "success_rate": len(succ) / n, "spl": float(np.mean([r["spl"] for r in rows])),
            "route_ratio_median": float(np.median([r["route_ratio"] for r in succ])) if succ else None,
            "gdist_m": float(np.mean([r["dist_m"] for r in succ])) if succ else None}


def evaluate_site(site, site_truth: dict, level_truths: dict[str, dict], cfg: SiteEvalConfig | None = None,
                  encoder=None) -> dict[str, Any]:
    """Cross-level success, SPL and route ratio by size class and by same/cross level, plus latency."""
    cfg = cfg or SiteEvalConfig()
    if encoder is None:
        from .encoders import get_encoder

        encoder = get_encoder(site.encoder_id)
    R = float(site_truth["success_radius_m"])
    by_kind: dict[str, list[dict]] = {}
    for o in site_truth["objects"]:
        by_kind.setdefault(o["name"], []).append(o)
    texts = sorted({q for o in site_truth["objects"] for q in o["queries"][: cfg.queries_per_object]})
    Z = dict(zip(texts, np.asarray(encoder.embed_text(texts), dtype=np.float32)))
    starts = {lv: [np.asarray(s, float) for s in level_truths[lv]["starts"][: cfg.starts_per_level]]
              for lv in site.levels}
    rows: list[dict] = []
    seen: set[tuple[str, str]] = set()
    for o in site_truth["objects"]:
        if (o["name"], o["level"]) in seen:
            continue
        seen.add((o["name"], o["level"]))
        inst = by_kind[o["name"]]
        levels_with = {i["level"] for i in inst}
        for q in o["queries"][: cfg.queries_per_object]:
            for lv0 in site.levels:
                if lv0 != o["level"] and lv0 in levels_with:
                    continue  # the kind is on the start level too: counted once, as same-level, from there
                for s in starts[lv0]:
                    res = site.query(Z[q], _start_pose(s), lv0, allow_stairs=cfg.allow_stairs)
                    g = res.result.goal_pose[:2]
                    on_goal = [i for i in inst if i["level"] == res.goal_level]
                    dist = min((float(np.linalg.norm(g - np.asarray(i["center"][:2]))) for i in on_goal),
                               default=math.inf)
                    ok_level = bool(on_goal)
                    success = ok_level and dist <= R
                    target = inst if lv0 not in levels_with else [i for i in inst if i["level"] == lv0]
                    lstar = min(optimal_length(site, level_truths, lv0, s[:2], i["level"], i["center"][:2], R,
                                               cfg.allow_stairs) for i in target)
                    length = float(res.route_cost_m)
                    spl = float(success) * lstar / max(length, lstar, 1e-9)
                    rows.append({"object": o["id"], "name": o["name"], "size_class": o["size_class"],
                                 "object_levels": sorted(levels_with), "start_level": lv0, "goal_level": res.goal_level,
                                 "kind": "same" if lv0 in levels_with else "cross", "level_correct": ok_level,
                                 "success": success, "dist_m": dist, "length_m": length, "optimal_m": lstar,
                                 "spl": spl, "route_ratio": length / lstar if lstar > 0 else 1.0,
                                 "transitions": [t.id for t in res.transitions]})
    groups: dict[str, Any] = {}
    for size in ("all", "large", "small"):
        sel = [r for r in rows if size == "all" or r["size_class"] == size]
        groups[size] = {"all": _summary(sel), "same": _summary([r for r in sel if r["kind"] == "same"]),
                        "cross": _summary([r for r in sel if r["kind"] == "cross"])}
        s, c = groups[size]["same"], groups[size]["cross"]
        groups[size]["cross_over_same_success"] = (c["success_rate"] / s["success_rate"]
                                                   if s.get("n") and c.get("n") and s["success_rate"] > 0 else None)
    report = {"site": site.site_id, "levels": site.levels, "success_radius_m": R, "config": asdict(cfg),
              "simulated": bool(site_truth.get("simulated", False)), "seed": site_truth.get("seed"),
              "groups": groups, "queries": rows}
    if cfg.latency_queries:
        report["latency_ms"] = latency(site, [r for r in rows], Z, site_truth, level_truths, cfg)
    return report


def latency(site, rows: list[dict], Z: dict, site_truth: dict, level_truths: dict, cfg: SiteEvalConfig
            ) -> dict[str, float]:
    """Median time of the site query vs the goal level's single-level query (same goals), ms."""
    objs = {o["id"]: o for o in site_truth["objects"]}
    picks = rows[:: max(1, len(rows) // max(1, cfg.latency_queries))][: cfg.latency_queries]
    jobs = []
    for r in picks:
        o = objs[r["object"]]
        s0 = np.asarray(level_truths[r["start_level"]]["starts"][0], float)
        sg = np.asarray(level_truths[o["level"]]["starts"][0], float)
        jobs.append((Z[o["queries"][0]], _start_pose(s0), r["start_level"], o["level"], _start_pose(sg)))
    for z, s0, lv0, lvg, sg in jobs[:2]:  # warm caches (route trees) as a serving map would have them
        site.query(z, s0, lv0, allow_stairs=cfg.allow_stairs)
        site.maps[lvg].query(z, sg)
    t_site, t_one = [], []
    for z, s0, lv0, _, _ in jobs:
        t = time.perf_counter()
        site.query(z, s0, lv0, allow_stairs=cfg.allow_stairs)
        t_site.append((time.perf_counter() - t) * 1e3)
    for z, _, _, lvg, sg in jobs:
        t = time.perf_counter()
        site.maps[lvg].query(z, sg)
        t_one.append((time.perf_counter() - t) * 1e3)
    ms, mo = float(np.median(t_site)), float(np.median(t_one))
    return {"n": len(jobs), "site_median": ms, "single_level_median": mo, "ratio": ms / mo if mo > 0 else None,
            "site_p90": float(np.percentile(t_site, 90)), "single_level_p90": float(np.percentile(t_one, 90))}


def format_site_table(rep: dict[str, Any]) -> str:
    lines = [f"site {rep['site']} ({', '.join(rep['levels'])}), R = {rep['success_radius_m']} m"
             + (", simulated sensor" if rep.get("simulated") else "")]
    lines.append(f"{'objects':8} {'starts':6} {'n':>5} {'level ok':>9} {'success':>8} {'SPL':>6} {'l/l* med':>9}")
    for size in ("large", "small", "all"):
        for kind in ("same", "cross"):
            s = rep["groups"][size][kind]
            if not s.get("n"):
                continue
            rr = s["route_ratio_median"]
            lines.append(f"{size:8} {kind:6} {s['n']:5d} {s['level_correct']:9.1%} {s['success_rate']:8.1%} "
                         f"{s['spl']:6.3f} {rr if rr is not None else float('nan'):9.2f}")
        r = rep["groups"][size]["cross_over_same_success"]
        if r is not None:
            lines.append(f"{size:8} cross/same success = {r:.2f}")
    lat = rep.get("latency_ms")
    if lat:
        lines.append(f"latency (median of {lat['n']}): site {lat['site_median']:.1f} ms, one level "
                     f"{lat['single_level_median']:.1f} ms, ratio {lat['ratio']:.2f}")
    return "\n".join(lines)
