"""Evaluation against simulator ground truth (DESIGN.md §8).

- Success: the final goal position is within ``R`` (the truth file's ``success_radius_m``)
  of the target object's centre, measured in the floor plane (x, y).
- SPL: ``S · l* / max(l, l*)``; ``l*`` is the shortest obstacle-free path from the start to
  the success disc (``lamp_core.sim.free_space_distance``), ``l`` the returned path length
  (start → coarse path → fine path).
- GDist: mean goal-to-object distance over successes.
Reported for easy (large) and hard (small) objects apart, for the implicit map (coarse +
fine), the implicit map without the fine stage, the paper's literal coarse stage (stored
node poses only) with the fine stage, and the explicit node baseline with the same sparse
nodes; plus memory at rest and query time. The paper's full set of comparisons (grid and
node baselines, memory matching, node selection, ablations, seeds) is ``lamp bench paper``
(:mod:`lamp_core.bench`), which scores with the same :class:`Scorer`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .baselines import DEFAULT_PRECISION, ExplicitNodeMap, precision_dtype
from .config import require_int
from .encoders import get_encoder
from .geometry import camera_quat_from_yaw


@dataclass(frozen=True)
class EvalConfig:
    queries_per_object: int = 2
    """How many of each object's query phrasings are asked."""
    starts: int = 3
    """How many of the truth file's start poses each query is asked from."""
    ablations: bool = True
    """Also evaluate the paper's literal coarse stage (stored node poses only: no extra
    headings, no edge support points), with its fine stage."""

    def __post_init__(self) -> None:
        require_int(self, "queries_per_object", "starts")


def _summ(rows: list[dict]) -> dict[str, Any]:
    if not rows:
        return {"n": 0, "success_rate": None, "spl": None, "gdist_m": None, "median_gdist_m": None}
    s = np.array([r["success"] for r in rows], dtype=float)
    spl = np.array([r["spl"] for r in rows])
    d = np.array([r["dist"] for r in rows])
    return {"n": len(rows), "success_rate": float(s.mean()), "spl": float(spl.mean()),
            "gdist_m": float(d[s > 0].mean()) if s.any() else None,
            "median_gdist_m": float(np.median(d[s > 0])) if s.any() else None,
            "mean_dist_m": float(d.mean())}


def summarize(rows: list[dict]) -> dict[str, dict[str, Any]]:
    """``{all, easy, hard}`` summaries (easy: large objects, hard: small) of scored rows."""
    return {"all": _summ(rows), "easy": _summ([r for r in rows if r["size_class"] == "large"]),
            "hard": _summ([r for r in rows if r["size_class"] == "small"])}


def truth_starts(truth: dict, n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The first ``n`` start entries ``[x, y, z, yaw]`` of ``truth`` and their camera poses ``[7]``."""
    starts = [np.asarray(s, dtype=np.float64) for s in truth["starts"][:n]]
    return starts, [np.concatenate([s[:3], camera_quat_from_yaw(s[3] if len(s) > 3 else 0.0)]) for s in starts]


class Scorer:
    """Success, SPL and distance of a goal against the truth (``l*`` cached per start and object)."""

    def __init__(self, truth: dict, starts: list[np.ndarray]):
        self.truth, self.starts = truth, starts
        self.R = float(truth["success_radius_m"])
        self._lstar: dict[tuple[int, str], float] = {}

    def lstar(self, si: int, obj: dict) -> float:
        from .sim import free_space_distance

        key = (si, obj["id"])
        if key not in self._lstar:
            c = np.asarray(obj["center"], dtype=np.float64)[:2]
            self._lstar[key] = float(free_space_distance(self.truth, self.starts[si][:2], c, self.R))
        return self._lstar[key]

    def score(self, obj: dict, si: int, goal_xy: np.ndarray, length: float) -> dict[str, Any]:
        c = np.asarray(obj["center"], dtype=np.float64)[:2]
        lstar = self.lstar(si, obj)
        dist = float(np.linalg.norm(np.asarray(goal_xy, dtype=np.float64)[:2] - c))
        success = dist <= self.R
        spl = float(success) * (lstar / max(length, lstar, 1e-9))
        return {"object": obj["id"], "size_class": obj["size_class"], "start": si,
                "success": success, "spl": spl, "dist": dist, "length": length}


def evaluate(lamp_map, truth: dict, cfg: EvalConfig | None = None) -> dict[str, Any]:
    cfg = cfg or EvalConfig()
    R = float(truth["success_radius_m"])
    enc = get_encoder(lamp_map.encoder_id)
    explicit = ExplicitNodeMap(lamp_map) if lamp_map.explicit is not None else None
    starts, start_poses = truth_starts(truth, cfg.starts)
    scorer = Scorer(truth, starts)
    rows: dict[str, list[dict]] = {"implicit": [], "implicit_coarse_only": [], "explicit": []}
    times: dict[str, list[float]] = {"implicit": [], "explicit": []}
    paper = None
    if cfg.ablations:
        from .planner import Planner

        base = lamp_map.planner
        pcfg = base.config.replace(coarse_headings=1, edge_support_m=0.0)
        paper = Planner(lamp_map.field, lamp_map.graph, None, None, pcfg,
                        visited=lamp_map.traversal, rig_offsets=lamp_map.rig_offsets)
        rows["implicit_paper_coarse"] = []
        times["implicit_paper_coarse"] = []
    _ = lamp_map.planner  # build the node cache outside the timings

    def record(method: str, obj: dict, si: int, goal_xy: np.ndarray, length: float) -> None:
        rows[method].append(scorer.score(obj, si, goal_xy, length))

    for obj in truth["objects"]:
        for text in obj["queries"][: cfg.queries_per_object]:
            z = enc.embed_text([text])[0]
            for si, sp in enumerate(start_poses):
                res = lamp_map.query(z, sp)
                record("implicit", obj, si, res.goal_pose[:2], res.length_m)
                # The coarse goal (before refinement) is the first candidate.
                coarse_xy = res.candidates[0].pose[:2]
                record("implicit_coarse_only", obj, si, coarse_xy,
                       res.coarse_length_m + float(np.linalg.norm(res.fine_poses[0, :2] - coarse_xy)))
                if paper is not None:
                    pr = paper.query(z, sp)
                    record("implicit_paper_coarse", obj, si, pr.goal_pose[:2], pr.length_m)
                if explicit is not None:
                    b = explicit.query(z, sp)
                    record("explicit", obj, si, b.goal_pose[:2], b.length_m)

    # Latency pass, apart from the accuracy pass so that methods do not interleave: every
    # (phrasing, start) once per method, text embedding included (the encoder's cache cleared).
    texts = [q for obj in truth["objects"] for q in obj["queries"][: cfg.queries_per_object]]
    runners = {"implicit": lambda z, sp: lamp_map.query(z, sp)}
    if paper is not None:
        runners["implicit_paper_coarse"] = paper.query
    if explicit is not None:
        runners["explicit"] = explicit.query
    for method, run in runners.items():
        if hasattr(enc, "_cache"):
            enc._cache.clear()
        for text in texts:
            for sp in start_poses:
                t = time.perf_counter()
                run(enc.embed_text([text])[0], sp)
                times[method].append((time.perf_counter() - t) * 1e3)

    sizes = (lamp_map.meta.get("sizes") or {})
    graph_b = int(sizes.get("graph.npz", 0))
    field_b = int(sizes.get("field.safetensors", 0))
    n_caps = int(lamp_map.meta.get("capture", {}).get("poses", 0))
    memory = {
        "implicit_bytes": field_b + graph_b,
        "explicit_bytes": graph_b + (explicit.nbytes() if explicit is not None else 0),
        # At the baselines' storage precision (fp16 by default, as the field; lamp_core.baselines).
        "dense_explicit_bytes": graph_b + n_caps * lamp_map.dim * np.dtype(precision_dtype(DEFAULT_PRECISION)).itemsize,
        "field_bytes": field_b, "graph_bytes": graph_b,
    }
    out: dict[str, Any] = {
        "site": lamp_map.site, "level": lamp_map.level, "success_radius_m": R,
        "nodes": lamp_map.graph.num_nodes, "queries": len(rows["implicit"]), "memory": memory,
        "methods": {}, "query_ms": {},
    }
    for m, rs in rows.items():
        if not rs:
            continue
        out["methods"][m] = summarize(rs)
    for m, ts in times.items():
        if ts:
            out["query_ms"][m] = {"p50": float(np.percentile(ts, 50)), "p95": float(np.percentile(ts, 95)),
                                  "mean": float(np.mean(ts))}
    return out


def format_table(rep: dict[str, Any]) -> str:
    def f(v, pct=False):
        if v is None:
            return "—"
        return f"{100 * v:.1f}%" if pct else f"{v:.2f}"

    lines = [f"site {rep['site']} level {rep['level']}: {rep['nodes']} nodes, {rep['queries']} queries, "
             f"success radius {rep['success_radius_m']} m",
             "",
             "| method | subset | n | success | SPL | GDist (m) |",
             "|---|---|---|---|---|---|"]
    for m, subsets in rep["methods"].items():
        for sub, s in subsets.items():
            lines.append(f"| {m} | {sub} | {s['n']} | {f(s['success_rate'], True)} | {f(s['spl'])} | "
                         f"{f(s['gdist_m'])} |")
    mem = rep["memory"]
    lines += ["", f"memory at rest: implicit {mem['implicit_bytes'] / 1e6:.2f} MB, explicit (same nodes) "
                  f"{mem['explicit_bytes'] / 1e6:.2f} MB, dense explicit (every capture pose) "
                  f"{mem['dense_explicit_bytes'] / 1e6:.2f} MB"]
    for m, q in rep["query_ms"].items():
        lines.append(f"query time {m}: p50 {q['p50']:.1f} ms, p95 {q['p95']:.1f} ms")
    return "\n".join(lines)
