"""The paper benchmark's report: tables in the paper's layout, a JSON of every number, plots.

:func:`aggregate` turns the per-seed rows of :func:`lamp_core.bench.run.run_bench` into
per-variant statistics (mean ± standard deviation over seeds, and a bootstrap 95% interval
of the success rate over all asked queries, resampled within each seed);
:func:`write_report` writes ``report.md``, ``results.json`` and the PNG plots.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..evaluate import summarize
from ..fsio import atomic_write_text
from .config import GROUPS, HEADLINE, SAMPLERS

SUBSETS = ("all", "easy", "hard")
METRICS = ("success_rate", "spl", "gdist_m")
PAPER_MAIN = [
    # The paper's Table (city 1.6 km x 1.8 km, success within 20 m): for reference only.
    ("Grid sparse (12 m)", "0.055 GB", "0.0001", "0.08", "0.07", "15.50", "0.0", "0.0", "—"),
    ("Node sparse (30k)", "0.057 GB", "0.0066", "0.41", "0.36", "12.69", "0.21", "0.17", "4.14"),
    ("Implicit (LAMP)", "0.057 GB", "0.8041", "0.67", "0.62", "6.36", "0.42", "0.38", "1.74"),
    ("Grid dense (0.4 m)", "56.34 GB", "0.1036", "0.83", "0.80", "2.44", "0.36", "0.33", "1.27"),
    ("Node dense (2M)", "3.962 GB", "0.3395", "0.67", "0.61", "7.51", "0.47", "0.41", "2.38"),
]
PAPER_SAMPLERS = {"RN": (0.48, 0.44, 4.34), "RDN": (0.45, 0.40, 5.31), "RW": (0.48, 0.43, 4.13),
                  "FF": (0.45, 0.41, 4.79), "S_vc only": (0.48, 0.43, 4.28), "+ S_u": (0.51, 0.47, 4.36),
                  "+ S_ss": (0.48, 0.44, 4.66), "all three": (0.51, 0.47, 4.05)}


# --------------------------------------------------------------------------- statistics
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


def _absent_stats(rows: list[dict], absent: list[dict]) -> dict[str, Any]:
    ps = np.array([r["score"] for r in rows], float)
    ns = np.array([a["score"] for a in absent], float)
    out = {"score_present": float(ps.mean()) if len(ps) else None,
           "score_absent": float(ns.mean()) if len(ns) else None, "auc": auc(ps, ns),
           "found_present": None, "rejected_absent": None, "auc_confidence": None, "sr_found": None}
    if rows and all(r.get("found") is not None for r in rows) and absent and all(a.get("found") is not None for a in absent):
        out["found_present"] = float(np.mean([r["found"] for r in rows]))
        out["rejected_absent"] = float(np.mean([not a["found"] for a in absent]))
        out["sr_found"] = float(np.mean([bool(r["success"]) and bool(r["found"]) for r in rows]))
    if rows and all(r.get("confidence") is not None for r in rows) and absent and \
            all(a.get("confidence") is not None for a in absent):
        out["auc_confidence"] = auc([r["confidence"] for r in rows], [a["confidence"] for a in absent])
    return out


def aggregate(doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per variant key: ``{subset: {metric: {mean, std, n}}, sr_ci: {subset: [lo, hi]},
    time_ms: {mean, p50, p95}, bytes_at_rest, ram_bytes, resident_bytes, prepare_s: {mean, std},
    absent: {stat: {mean, std}}, seeds}``."""
    nboot = int(doc.get("bench_preset", {}).get("bootstrap", 1000))
    out: dict[str, dict[str, Any]] = {}
    for key, res in doc["results"].items():
        per = res["per_seed"]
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
        ms = np.array([r["ms"] for p in per.values() for r in p["rows"]], float)
        a["time_ms"] = {"mean": float(ms.mean()), "p50": float(np.percentile(ms, 50)),
                        "p95": float(np.percentile(ms, 95))} if len(ms) else None
        for f in ("bytes_at_rest", "ram_bytes", "resident_bytes", "prepare_s", "nodes", "cells", "cell_m"):
            vals = [p.get(f) for p in per.values()]
            if any(v is not None for v in vals):
                a[f] = _ms(vals)
        ab = {s: _absent_stats(p["rows"], p.get("absent", [])) for s, p in per.items()}
        a["absent"] = {k: _ms([ab[s][k] for s in per]) for k in next(iter(ab.values()))}
        out[key] = a
    return out


# --------------------------------------------------------------------------- formatting
def _f(st: dict | None, digits: int = 2, scale: float = 1.0) -> str:
    if not st or st.get("mean") is None:
        return "—"
    m = st["mean"] * scale
    if st.get("n", 1) > 1:
        return f"{m:.{digits}f} ± {st['std'] * scale:.{digits}f}"
    return f"{m:.{digits}f}"


def _mb(st: dict | None) -> str:
    if not st or st.get("mean") is None:
        return "—"
    v = st["mean"] / 1e6
    return f"{v:.3g}" if v < 100 else f"{v:.0f}"


def _ci(a: dict, sub: str = "all") -> str:
    ci = a.get("sr_ci", {}).get(sub)
    return "—" if not ci else f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def _time(a: dict) -> str:
    t = a.get("time_ms")
    return "—" if not t else f"{t['mean']:.2f}"


def _size(v: dict, a: dict) -> str:
    """Nodes, or cells and cell size, of a row (mean over seeds)."""
    def m(f):
        st = a.get(f)
        return None if not st or st.get("mean") is None else st["mean"]

    if v["kind"] == "grid" and m("cells") is not None:
        return f"{m('cells'):.0f} cells of {m('cell_m'):.2f} m"
    return "—" if m("nodes") is None else f"{m('nodes'):.0f} nodes"


def _rows(doc: dict, group: str, kind: str | None = None) -> list[tuple[dict, str]]:
    return [(v, v["key"]) for v in doc["variants"] if v["group"] == group and (kind is None or v["kind"] == kind)]


def main_table(doc: dict, agg: dict) -> list[str]:
    lines = ["| Method | Size | At rest (MB) | RAM at query (MB) | Caches (MB) | Time (ms) | SR easy | SPL easy | "
             "GDist easy (m) | SR hard | SPL hard | GDist hard (m) | SR all (95% CI) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for v, k in _rows(doc, "main"):
        a = agg.get(k)
        if a is None:
            continue
        e, h = a["easy"], a["hard"]
        lines.append(f"| {v['name']} | {_size(v, a)} | {_mb(a.get('bytes_at_rest'))} | {_mb(a.get('ram_bytes'))} | "
                     f"{_mb(a.get('resident_bytes'))} | "
                     f"{_time(a)} | {_f(e['success_rate'])} | "
                     f"{_f(e['spl'])} | {_f(e['gdist_m'])} | {_f(h['success_rate'])} | {_f(h['spl'])} | "
                     f"{_f(h['gdist_m'])} | {_f(a['all']['success_rate'])} {_ci(a)} |")
    return lines


def per_seed_table(doc: dict) -> list[str]:
    """SR (all queries) of each main row on each seed."""
    seeds = [str(x) for x in doc["seeds"]]
    lines = ["| Method | " + " | ".join(f"seed {x}" for x in seeds) + " |", "|---|" + "---|" * len(seeds)]
    for v, k in _rows(doc, "main"):
        per = doc["results"].get(k, {}).get("per_seed", {})
        cells = [f"{np.mean([r['success'] for r in per[x]['rows']]):.2f}" if x in per and per[x]["rows"] else "—"
                 for x in seeds]
        lines.append(f"| {v['name']} | " + " | ".join(cells) + " |")
    return lines


def ablation_table(doc: dict, agg: dict, group: str) -> list[str]:
    lines = ["| Variant | At rest (MB) | RAM at query (MB) | Time (ms) | SR all (95% CI) | SR easy | SR hard | SPL | "
             "GDist (m) | seeds |", "|---|---|---|---|---|---|---|---|---|---|"]
    for v, k in _rows(doc, group):
        a = agg.get(k)
        if a is None:
            continue
        lines.append(f"| {v['name']} ({_size(v, a)}) | {_mb(a.get('bytes_at_rest'))} | {_mb(a.get('ram_bytes'))} | "
                     f"{_time(a)} | "
                     f"{_f(a['all']['success_rate'])} {_ci(a)} | {_f(a['easy']['success_rate'])} | "
                     f"{_f(a['hard']['success_rate'])} | {_f(a['all']['spl'])} | {_f(a['all']['gdist_m'])} | "
                     f"{len(a['seeds'])} |")
    return lines


def selection_table(doc: dict, agg: dict) -> list[str]:
    lines = ["| Sampler | Implicit SR | Implicit SPL | Implicit GDist (m) | Node SR | Node SPL | Node GDist (m) | "
             "paper (implicit) SR / SPL / GDist |", "|---|---|---|---|---|---|---|---|"]
    by = {(v["name"], v["kind"]): agg.get(k) for v, k in _rows(doc, "samplers")}
    names = [n for n, _ in SAMPLERS] + sorted({n for n, _ in by} - {n for n, _ in SAMPLERS})
    for n in names:
        im, nd = by.get((n, "implicit")), by.get((n, "node"))
        if im is None and nd is None:
            continue
        cells = []
        for a in (im, nd):
            cells += ["—"] * 3 if a is None else [_f(a["all"]["success_rate"]), _f(a["all"]["spl"]),
                                                  _f(a["all"]["gdist_m"])]
        p = PAPER_SAMPLERS.get(n)
        cells.append(" / ".join(f"{x:.2f}" for x in p) if p else "—")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def absent_table(doc: dict, agg: dict) -> list[str]:
    lines = ["| Method | mean best score, present | mean best score, absent | AUC (score) | AUC (confidence) | "
             "found on present | rejected on absent | SR, 'not found' counted as failure |",
             "|---|---|---|---|---|---|---|---|"]
    seen = set()
    for v in doc["variants"]:
        if v["group"] != "main" or v["key"] in seen or v["key"] not in agg:
            continue
        seen.add(v["key"])
        ab = agg[v["key"]]["absent"]
        lines.append(f"| {v['name']} | {_f(ab['score_present'], 3)} | {_f(ab['score_absent'], 3)} | {_f(ab['auc'])} | "
                     f"{_f(ab['auc_confidence'])} | {_f(ab['found_present'])} | {_f(ab['rejected_absent'])} | "
                     f"{_f(ab['sr_found'])} |")
    return lines


GROUP_TITLES = {
    "sizes": "Success against memory (more sizes of each method, beside the main rows)",
    "coarse": "Ablation: coarse stage",
    "fine": "Ablation: fine stage (the approach step along the optical axis; the field search, λ per metre of offset)",
    "prior": "Ablation: prior on the concentration (field retrained per row)",
    "field": "Ablation: field size presets (field retrained per row)",
}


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


CLAIMS = (
    # (claim, row a, row b, the paper's SR easy a - b)
    ("implicit beats the memory-matched sparse node map", HEADLINE,
     "Node sparse (memory-matched, LAMP nodes)", 0.67 - 0.41),
    ("implicit beats the memory-matched sparse grid", HEADLINE, "Grid sparse (memory-matched)", 0.67 - 0.08),
    ("the dense grid beats implicit (at many times its memory)", "Grid dense (0.5 m)", HEADLINE, 0.83 - 0.67),
    ("implicit is on a par with the dense node map", HEADLINE, "Node dense (every capture pose)", 0.67 - 0.67),
    ("LAMP's score (all three) beats random nodes for the implicit map", "all three", "RN", 0.51 - 0.48),
)


def claims_table(doc: dict) -> list[str]:
    """The paper's comparative claims, measured here as paired SR differences (easy objects,
    as the paper's headline numbers)."""
    names: dict[str, str] = {}
    for v in doc["variants"]:
        if v["kind"] == "implicit" or v["group"] != "samplers":
            names.setdefault(v["name"], v["key"])
    lines = ["| claim | paper: SR easy difference | measured: SR easy difference (95% CI) | measured: SR all "
             "difference (95% CI) | agrees? |", "|---|---|---|---|---|"]
    for claim, a, b, paper in CLAIMS:
        if a not in names or b not in names:
            continue
        de, da = (paired_difference(doc, names[a], names[b], sub) for sub in ("easy", "all"))
        if de is None or da is None:
            continue

        def cell(d):
            return f"{d['diff']:+.2f} [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}]" if d["ci"] else f"{d['diff']:+.2f}"

        lo, hi = de["ci"] or (de["diff"], de["diff"])
        if abs(paper) < 0.05:
            verdict = "yes" if lo <= 0 <= hi else "no"
        elif paper > 0:
            verdict = "yes" if lo > 0 else ("no" if hi < 0 else "not resolved")
        else:
            verdict = "yes" if hi < 0 else ("no" if lo > 0 else "not resolved")
        lines.append(f"| {claim} | {paper:+.2f} | {cell(de)} | {cell(da)} | {verdict} |")
    return lines


def render_markdown(doc: dict, agg: dict, plots: list[str]) -> str:
    mi = doc["machine"]
    seeds = ", ".join(str(s) for s in doc["seeds"])
    bp = doc["bench_preset"]
    si = next(iter(doc["seed_info"].values()), {})
    md = [f"# Paper benchmark — preset `{doc['preset']}`, seeds {seeds}", "",
          f"Machine: {mi['cpu']}, {mi['cores']} core(s) available, torch {mi['torch']} with "
          f"{mi['torch_threads']} thread(s), no GPU. Wall time {doc['wall_s'] / 60:.1f} min. {doc['created']}.", "",
          "**Simulated sites**: the sensor is the simulated semantic camera (MiniLM text embeddings of what is "
          "in view), not real images. Settings were tuned on seed 0; these seeds are held out.", "",
          f"Per seed: {si.get('present_queries', '?')} present-target queries ({bp['queries_per_object']} phrasings "
          f"per object x {bp['starts']} starts), {si.get('absent_queries', '?')} absent-target queries; "
          f"{si.get('capture_poses', '?')} capture poses. Success within {doc['success_radius_m']:g} m "
          "of the object's centre (floor plane); easy = large objects (≥ 1 m³), hard = small. Cells: mean ± "
          "standard deviation over seeds; the 95% interval of SR is a bootstrap over all asked queries "
          "(resampled within each seed). At rest: bytes of what answers a query (implicit: field + "
          "graph + traversal + keyframes + atoms + bundle.json; node maps: vectors + poses + routing graph; grids: "
          "observed cells + routing graph); the baselines' vectors at their storage precision (fp16 unless the "
          "row says fp32, as the implicit map's field, keyframes and atoms). RAM at query: everything the loaded "
          "map holds to answer (implicit: the field's weights, the planner's float32 caches of the field at the "
          "nodes' headings and edge support points, the keyframe memory, graph, KD-trees; baselines: their "
          "vectors as a float32 working copy, poses, graph, KD-trees); caches: the part of it added at query "
          "time beyond what was loaded. Time: one query, goal embedding given (text embedding "
          f"{si.get('timing', {}).get('text_embed_ms_per_query', float('nan')):.2f} ms a query, the same for "
          "every method).", "",
          "## Main comparison (the paper's table layout)", ""]
    md += main_table(doc, agg)
    if len(doc["seeds"]) > 1:
        md += ["", "Success rate (all queries) per seed:", ""] + per_seed_table(doc)
    md += ["", "How this setting differs from the paper's: the sites are simulated (roads on a grid, "
           "buildings as boxes, objects within 6 m of a road) and much smaller than its 1.6 km × 1.8 km city; "
           f"success needs {doc['success_radius_m']:g} m, not 20 m; the sensor mixes MiniLM text embeddings of "
           "what is in view instead of CLIP on photographs; the robot carries 4 cameras 90° apart; the grid "
           "baselines splat one embedding per image over its view frustum (CoW style) rather than "
           "per-pixel features projected by depth (VLMaps), because the simulated camera has no pixels; "
           "every method routes on the implicit map's graph or its own sparse graph, not on an occupancy map.",
           "", "The paper's figures (city 1.6 km × 1.8 km, success within 20 m), for reference:", "",
           "| Method | Memory | Time (s) | SR easy | SPL easy | GDist easy | SR hard | SPL hard | GDist hard |",
           "|---|---|---|---|---|---|---|---|---|"]
    md += ["| " + " | ".join(r) + " |" for r in PAPER_MAIN]
    if any(v["group"] == "samplers" for v in doc["variants"]):
        md += ["", "## Node selection (same trained field per seed; implicit map and the node baseline on the "
               "same sampled nodes)", ""] + selection_table(doc, agg)
    for g in GROUPS:
        if g in ("main", "samplers") or not any(v["group"] == g for v in doc["variants"]):
            continue
        md += ["", f"## {GROUP_TITLES.get(g, g)}", ""] + ablation_table(doc, agg, g)
    claims = claims_table(doc)
    if len(claims) > 2:
        md += ["", "## The paper's claims, measured here", "",
               "Paired differences of success rate over the same queries (a − b). \"agrees\": the 95% "
               "interval of the easy-object difference (the paper's headline subset) excludes 0 on the paper's "
               "side, or contains 0 where the paper's difference is under 0.05 (no difference); \"not "
               "resolved\": the interval contains 0.", ""] + claims
    md += ["", "## Absent targets (queries for things that are not on the site)", "",
           "AUC: the method's best score (or its confidence) as a detector of present against absent "
           "targets (0.5 = no separation). `found` / `confidence` appear when the method's answer has them.", ""]
    md += absent_table(doc, agg)
    md += ["", "## Stages", "", "| seed | site (s) | builds | variants total (s) |", "|---|---|---|---|"]
    for s, info in doc["seed_info"].items():
        builds = "; ".join(f"{json.dumps(b['build']) if b['build'] else 'base'}: "
                           + ("cached" if b["cached"] else f"{b['build_s']:.0f} s") for b in info["builds"])
        md.append(f"| {s} | {info['timing']['site_s']:.1f} | {builds} | {info['timing']['total_s']:.0f} |")
    if plots:
        md += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(md) + "\n"


# --------------------------------------------------------------------------- plots
KIND_COLOURS = {"implicit": "tab:red", "node": "tab:blue", "grid": "tab:green"}


def plot_memory(doc: dict, agg: dict, path: Path) -> None:
    """Success rate against memory at rest (left) and RAM at query time (right, where recorded)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(15, 5.5), sharey=True)
    seen: set[str] = set()
    names: list[str] = []
    for v in doc["variants"]:
        a = agg.get(v["key"])
        if a is None or v["key"] in seen or v["group"] not in ("main", "sizes", "field"):
            continue
        b, sr = (a.get("bytes_at_rest") or {}).get("mean"), a["all"]["success_rate"]
        if b is None or sr["mean"] is None:
            continue
        seen.add(v["key"])
        names.append(f"{len(names) + 1:>2}  {v['name']}")
        for ax, x in zip(axes, (b, (a.get("ram_bytes") or {}).get("mean"))):
            if x is None:
                continue
            ax.errorbar(x / 1e6, sr["mean"], yerr=sr["std"] or 0, fmt="o", color=KIND_COLOURS[v["kind"]], capsize=3)
            ax.annotate(str(len(names)), (x / 1e6, sr["mean"]), fontsize=8, xytext=(4, 3), textcoords="offset points")
    for ax, what in zip(axes, ("memory at rest", "RAM at query time")):
        for k, c in KIND_COLOURS.items():
            ax.plot([], [], "o", color=c, label=k)
        ax.set_xscale("log")
        ax.set_xlabel(f"{what} (MB, log scale)")
        ax.set_ylim(0, 1)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right")
    axes[0].set_ylabel("success rate (all queries)")
    fig.suptitle(f"success against memory — {doc['preset']}, seeds {', '.join(map(str, doc['seeds']))} "
                 "(simulated sensor)", fontsize=9)
    fig.text(0.75, 0.95, "\n".join(names), fontsize=7, va="top", family="monospace")
    fig.tight_layout(rect=(0, 0, 0.74, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_topdown(doc: dict, path_prefix: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    site = doc["figures"].get("_site")
    if not site:
        return []
    R = doc["success_radius_m"]
    methods = [(v["name"], doc["figures"][v["key"]]) for v in doc["variants"]
               if v["group"] == "main" and v["key"] in doc["figures"]]
    out = []
    for qn, (obj, text) in enumerate(zip(site["objects"], site["texts"])):
        n = len(methods)
        cols = min(n, 4)
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
        trav = np.asarray(site["traversal"])
        for i, (name, fig_data) in enumerate(methods):
            ax = axes[i // cols][i % cols]
            for x0, y0, x1, y1 in site["obstacles"]:
                ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.8", zorder=2))
            if len(trav):
                ax.plot(trav[:, 0], trav[:, 1], "-", color="0.6", lw=0.5)
            p = next((d for d in fig_data["paths"] if d["text"] == text), None)
            if p and p.get("map"):
                mp = np.asarray(p["map"], dtype=float)
                sc = ax.scatter(mp[:, 0], mp[:, 1], c=mp[:, 2], s=4, cmap="viridis", zorder=1)
                fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.01).ax.tick_params(labelsize=5)
            c = obj["center"]
            ax.add_patch(Circle(c, R, fill=False, ls="--", color="tab:green"))
            ax.plot(*c, "*", color="tab:green", ms=12, label="true object", zorder=4)
            if p:
                pts = np.asarray(p["path"])
                ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:blue", lw=1.5, label="route", zorder=3)
                ax.plot(*p["goal"], "X", color="tab:red" if not p["success"] else "tab:orange", ms=10, label="goal",
                        zorder=4)
            ax.plot(*site["start"], "o", color="k", ms=5, label="start", zorder=4)
            ax.set_title(f"{name}\n{'success' if p and p['success'] else 'failure'}", fontsize=8)
            ax.set_aspect("equal")
            b = site["bounds"]
            ax.set_xlim(b["min"][0], b["max"][0])
            ax.set_ylim(b["min"][1], b["max"][1])
            ax.tick_params(labelsize=6)
        for j in range(n, rows * cols):
            axes[j // cols][j % cols].axis("off")
        axes[0][0].legend(fontsize=6, loc="upper right")
        fig.suptitle(f"“{text}” — {obj['name']} (seed {site['seed']}, simulated sensor)", fontsize=10)
        fig.tight_layout()
        p_out = Path(f"{path_prefix}_{qn}.png")
        fig.savefig(p_out, dpi=100)
        plt.close(fig)
        out.append(p_out)
    return out


# --------------------------------------------------------------------------- writer
def write_report(doc: dict[str, Any], out_dir: str | Path, plots: bool = True) -> dict[str, Path]:
    """Write ``report.md``, ``results.json`` (every number, per-query rows included) and the
    plots into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    agg = aggregate(doc)
    doc = {**doc, "aggregate": agg}
    written: dict[str, Path] = {}
    names: list[str] = []
    if plots:
        pm = out / "success_vs_memory.png"
        plot_memory(doc, agg, pm)
        written["success_vs_memory"] = pm
        names.append(pm.name)
        for i, p in enumerate(plot_topdown(doc, out / "topdown")):
            written[f"topdown_{i}"] = p
            names.append(p.name)
    atomic_write_text(out / "results.json", json.dumps(doc, separators=(",", ":"), default=lambda o: o.tolist()))
    written["results"] = out / "results.json"
    atomic_write_text(out / "report.md", render_markdown(doc, agg, names))
    written["report"] = out / "report.md"
    return written
