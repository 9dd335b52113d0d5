"""Statistics of the paper benchmark: per-variant aggregates over seeds, bootstrap intervals,
paired differences, the absent-target detector numbers and the fine stage's moves."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..evaluate import summarize

SUBSETS = ("all", "easy", "hard")
METRICS = ("success_rate", "spl", "gdist_m")


def _ms(vals: list[float | None]) -> dict[str, Any]:
    v = np.array([x for x in vals if x is not None and np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}


def bootstrap_ci(groups: list[np.ndarray], n: int, seed: int = 0) -> tuple[float, float] | None:
    """95% percentile interval of the pooled mean of ``groups`` (arrays of 0/1 or values),
    resampling with replacement within each group."""
    groups = [np.asarray(g, dtype=float) for g in groups if len(g)]
    if not groups:
        return None
    rng = np.random.default_rng(seed)
    total = sum(len(g) for g in groups)
    stats = np.zeros(n)
    for g in groups:
        idx = rng.integers(0, len(g), size=(n, len(g)))
        stats += g[idx].sum(1)
    stats /= total
    return float(np.quantile(stats, 0.025)), float(np.quantile(stats, 0.975))


def auc(pos: np.ndarray, neg: np.ndarray) -> float | None:
    """Area under the ROC curve of a score separating ``pos`` from ``neg`` (ties count ½)."""
    from scipy.stats import rankdata

    pos, neg = np.asarray(pos, float), np.asarray(neg, float)
    if len(pos) == 0 or len(neg) == 0:
        return None
    r = rankdata(np.concatenate([pos, neg]))
    return float((r[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def _absent_stats(rows: list[dict], absent: list[dict], threshold: float | None = None) -> dict[str, Any]:
    """Scores of present against absent targets; ``found`` (the method's own, or, for a method
    without one, ``score >= threshold``: a detector calibrated on the tuning seeds) and the SR
    with "not found" counted as a failure."""
    ps = np.array([r["score"] for r in rows], float)
    ns = np.array([a["score"] for a in absent], float)
    out = {"score_present": float(ps.mean()) if len(ps) else None,
           "score_absent": float(ns.mean()) if len(ns) else None, "auc": auc(ps, ns),
           "found_present": None, "rejected_absent": None, "auc_confidence": None, "sr_found": None}
    own = bool(rows) and all(r.get("found") is not None for r in rows) and bool(absent) and \
        all(a.get("found") is not None for a in absent)
    if own:
        fp, fa = [bool(r["found"]) for r in rows], [bool(a["found"]) for a in absent]
    elif threshold is not None and rows:
        fp, fa = [float(r["score"]) >= threshold for r in rows], [float(a["score"]) >= threshold for a in absent]
    else:
        fp = fa = None
    if fp is not None:
        out["found_present"] = float(np.mean(fp))
        out["rejected_absent"] = float(np.mean([not f for f in fa])) if fa else None
        out["sr_found"] = float(np.mean([bool(r["success"]) and f for r, f in zip(rows, fp)]))
        for sub, c in (("easy", "large"), ("hard", "small")):
            keep = [bool(r["success"]) and f for r, f in zip(rows, fp) if r["size_class"] == c]
            out[f"sr_found_{sub}"] = float(np.mean(keep)) if keep else None
    if rows and all(r.get("confidence") is not None for r in rows) and absent and \
            all(a.get("confidence") is not None for a in absent):
        out["auc_confidence"] = auc([r["confidence"] for r in rows], [a["confidence"] for a in absent])
    return out


def found_rows(rows: list[dict], threshold: float | None) -> list[bool] | None:
    """Per present row: was the target reported found (the method's own ``found``, else the
    best score against ``threshold``)? None when neither is known."""
    if rows and all(r.get("found") is not None for r in rows):
        return [bool(r["found"]) for r in rows]
    if threshold is None:
        return None
    return [float(r["score"]) >= threshold for r in rows]


def thresholds_by_key(doc: dict[str, Any]) -> dict[str, float]:
    """The calibrated best-score thresholds of ``doc["found_thresholds"]`` (by row name) by
    variant key, for the rows without a detector of their own."""
    th = (doc.get("found_thresholds") or {}).get("rows", {})
    return {v["key"]: float(th[v["name"]]["threshold"]) for v in doc.get("variants", []) if v["name"] in th}


def aggregate(doc: dict[str, Any], seeds: list[str] | None = None,
              keys: list[str] | None = None) -> dict[str, dict[str, Any]]:
    """Per variant key: ``{subset: {metric: {mean, std, n}}, sr_ci: {subset: [lo, hi]},
    time_ms: {mean, p50, p95}, bytes_at_rest, ram_bytes, resident_bytes, prepare_s: {mean, std},
    absent: {stat: {mean, std}}, seeds}``; over ``seeds`` only when given, of ``keys`` only when given."""
    nboot = int(doc.get("bench_preset", {}).get("bootstrap", 1000))
    thresholds = thresholds_by_key(doc)
    out: dict[str, dict[str, Any]] = {}
    for key, res in doc["results"].items():
        if keys is not None and key not in keys:
            continue
        per = res["per_seed"]
        if seeds is not None:
            per = {s: p for s, p in per.items() if s in seeds}
        if not per:
            continue
        summ = {s: summarize(p["rows"]) for s, p in per.items()}
        a: dict[str, Any] = {"seeds": sorted(per, key=int)}
        for sub in SUBSETS:
            a[sub] = {m: _ms([summ[s][sub][m] for s in per]) for m in METRICS}
            a[sub]["n"] = int(sum(summ[s][sub]["n"] for s in per))
        a["sr_ci"] = {}
        for sub in SUBSETS:
            keep = (lambda r: True) if sub == "all" else (lambda r, c={"easy": "large", "hard": "small"}[sub]:
                                                          r["size_class"] == c)
            ci = bootstrap_ci([np.array([r["success"] for r in p["rows"] if keep(r)], float) for p in per.values()],
                              nboot)
            a["sr_ci"][sub] = list(ci) if ci else None
        ms = np.array([r["ms"] for p in per.values() for r in p["rows"] if r.get("ms") is not None], float)
        a["time_ms"] = {"mean": float(ms.mean()), "p50": float(np.percentile(ms, 50)),
                        "p95": float(np.percentile(ms, 95))} if len(ms) else None
        for f in ("bytes_at_rest", "ram_bytes", "resident_bytes", "prepare_s", "nodes", "cells", "cell_m"):
            vals = [p.get(f) for p in per.values()]
            if any(v is not None for v in vals):
                a[f] = _ms(vals)
        ab = {s: _absent_stats(p["rows"], p.get("absent", []), thresholds.get(key)) for s, p in per.items()}
        a["absent"] = {k: _ms([ab[s][k] for s in per]) for k in next(iter(ab.values()))}
        fr = {s: found_rows(p["rows"], thresholds.get(key)) for s, p in per.items()}
        if all(f is not None for f in fr.values()):
            ci = bootstrap_ci([np.array([bool(r["success"]) and f for r, f in zip(p["rows"], fr[s])], float)
                               for s, p in per.items()], nboot)
            a["sr_found_ci"] = list(ci) if ci else None
            own = all(r.get("found") is not None for p in per.values() for r in p["rows"])
            a["found_by"] = "own" if own else f"best score >= {thresholds[key]:.3f}"
        fine = [r for p in per.values() for r in p["rows"] if r.get("coarse_dist") is not None]
        if fine:
            a["fine_moves"] = fine_moves(fine)
        out[key] = a
    return out


MOVE_EPS_M = 0.01
"""A fine stage that moved the goal less than this (m, floor plane) left it where it was."""


def fine_moves(rows: list[dict]) -> dict[str, Any]:
    """How the fine stage moved the goal from the coarse stage's viewing pose (rows with
    ``coarse_dist``): per subset the share of queries that ended closer to the object (by more
    than :data:`MOVE_EPS_M`), farther, or where they were, and the median / largest travel."""
    out: dict[str, Any] = {}
    for sub, keep in (("all", None), ("easy", "large"), ("hard", "small")):
        rs = [r for r in rows if keep is None or r["size_class"] == keep]
        if not rs:
            out[sub] = None
            continue
        d0 = np.array([r["coarse_dist"] for r in rs])
        d1 = np.array([r["dist"] for r in rs])
        tr = np.array([r.get("fine_travel_m", 0.0) for r in rs])
        moved = tr >= MOVE_EPS_M
        out[sub] = {"n": len(rs), "closer": float(np.mean(moved & (d1 < d0 - MOVE_EPS_M))),
                    "farther": float(np.mean(moved & (d1 > d0 + MOVE_EPS_M))),
                    "unmoved": float(np.mean(~moved)),
                    "closer_of_moved": float(np.mean((d1 < d0 - MOVE_EPS_M)[moved])) if moved.any() else None,
                    "median_travel_m": float(np.median(tr)), "max_travel_m": float(tr.max())}
    return out



def paired_difference(doc: dict, key_a: str, key_b: str, sub: str = "all", n: int = 2000,
                      seed: int = 0) -> dict[str, Any] | None:
    """SR(a) - SR(b) over the same asked queries (rows align: every variant asks the same
    queries in the same order), with a paired bootstrap 95% interval (queries resampled
    within each seed)."""
    ra, rb = doc["results"].get(key_a, {}).get("per_seed", {}), doc["results"].get(key_b, {}).get("per_seed", {})
    keep = {"all": None, "easy": "large", "hard": "small"}[sub]
    diffs = []
    for s in sorted(set(ra) & set(rb), key=int):
        a = [r for r in ra[s]["rows"] if keep is None or r["size_class"] == keep]
        b = [r for r in rb[s]["rows"] if keep is None or r["size_class"] == keep]
        if len(a) != len(b) or not a:
            return None
        diffs.append(np.array([float(x["success"]) - float(y["success"]) for x, y in zip(a, b)]))
    if not diffs:
        return None
    pooled = np.concatenate(diffs)
    ci = bootstrap_ci(diffs, n, seed)
    return {"diff": float(pooled.mean()), "ci": list(ci) if ci else None, "n": int(len(pooled))}
