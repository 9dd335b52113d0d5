"""The paper benchmark's report: tables in the paper's layout, a JSON of every number, plots.

:func:`aggregate` turns the per-seed rows of :func:`lamp_core.bench.run.run_bench` into
per-variant statistics (mean ± standard deviation over seeds, and a bootstrap 95% interval
of the success rate over all asked queries, resampled within each seed);
:func:`write_report` writes ``report.md``, ``results.json`` and the PNG plots.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..fsio import atomic_write_text
from .claims import (BEST_EQUAL_MEMORY, CLAIMS, best_equal_memory, claims_table, is_memory_matched,  # noqa: F401
                     paper_verdict, verdict)
from .config import GROUPS, SAMPLERS
from .plots import KIND_COLOURS, plot_memory, plot_topdown  # noqa: F401
from .stats import (METRICS, MOVE_EPS_M, SUBSETS, _absent_stats, _ms, aggregate, auc, bootstrap_ci,  # noqa: F401
                    fine_moves, found_rows, paired_difference, thresholds_by_key)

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


def _sr_found(a: dict) -> str:
    """SR with "not found" counted as a failure, with its interval; "—" for a method with no detector."""
    st = (a.get("absent") or {}).get("sr_found")
    if not st or st.get("mean") is None:
        return "—"
    ci = a.get("sr_found_ci")
    return _f(st) + ("" if not ci else f" [{ci[0]:.2f}, {ci[1]:.2f}]")


def main_table(doc: dict, agg: dict) -> list[str]:
    lines = ["| Method | Size | At rest (MB) | RAM at query (MB) | Caches (MB) | Time (ms) | SR easy | SPL easy | "
             "GDist easy (m) | SR hard | SPL hard | GDist hard (m) | SR all (95% CI) | SR all, not found = failure |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for v, k in _rows(doc, "main"):
        a = agg.get(k)
        if a is None:
            continue
        e, h = a["easy"], a["hard"]
        lines.append(f"| {v['name']} | {_size(v, a)} | {_mb(a.get('bytes_at_rest'))} | {_mb(a.get('ram_bytes'))} | "
                     f"{_mb(a.get('resident_bytes'))} | "
                     f"{_time(a)} | {_f(e['success_rate'])} | "
                     f"{_f(e['spl'])} | {_f(e['gdist_m'])} | {_f(h['success_rate'])} | {_f(h['spl'])} | "
                     f"{_f(h['gdist_m'])} | {_f(a['all']['success_rate'])} {_ci(a)} | {_sr_found(a)} |")
    return lines


def memory_table(doc: dict, agg: dict) -> list[str]:
    """Bytes at rest and in RAM of every main row, beside the headline row's."""
    from .config import HEADLINE

    ref = next((agg.get(v["key"]) for v in doc["variants"] if v["name"] == HEADLINE), None)

    def mean(a, f):
        st = a.get(f) if a else None
        return None if not st or st.get("mean") is None else st["mean"]

    r0, m0 = mean(ref, "bytes_at_rest"), mean(ref, "ram_bytes")
    lines = ["At rest: the bytes of what answers a query (the bundle's parts: field, graph, traversal, keyframe "
             "memory, site atoms, bundle.json; the baselines' stored vectors at their precision, poses, routing "
             "graph). In RAM: everything the loaded map holds to answer, counted array by array "
             "(`lamp_core.baselines.ram_nbytes`): the implicit map's field weights and the planner's float32 "
             "caches of the field at every node heading and edge support point, its keyframe memory, graph and "
             "KD-trees; the baselines' float32 working copy of their vectors, poses, graph and KD-trees. "
             "Caches: the part of the RAM added at query time. × headline: the row's bytes over the headline "
             "row's (at rest / in RAM).", "",
             "| Method | At rest (MB) | In RAM at query (MB) | of which caches (MB) | RAM / at rest | "
             "× headline at rest | × headline in RAM |", "|---|---|---|---|---|---|---|"]
    for v, k in _rows(doc, "main"):
        a = agg.get(k)
        if a is None:
            continue
        r, m = mean(a, "bytes_at_rest"), mean(a, "ram_bytes")

        def ratio(x, y):
            return "—" if x is None or not y else f"{x / y:.2g}"

        lines.append(f"| {v['name']} | {_mb(a.get('bytes_at_rest'))} | {_mb(a.get('ram_bytes'))} | "
                     f"{_mb(a.get('resident_bytes'))} | {ratio(m, r)} | {ratio(r, r0)} | {ratio(m, m0)} |")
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


def common_seeds(doc: dict, keys: list[str]) -> list[str]:
    """The seeds every one of ``keys`` ran on (the rows of one table are compared on these only)."""
    sets = [set(doc["results"].get(k, {}).get("per_seed", {})) for k in keys]
    sets = [x for x in sets if x]
    return sorted(set.intersection(*sets), key=int) if sets else []


def ablation_table(doc: dict, agg: dict, group: str) -> list[str]:
    """One ablation table, every row on the same seeds (those all its rows ran on: rows that
    retrain the field may run on fewer seeds than the others; the others are then shown on those
    seeds only)."""
    rows = [(v, k) for v, k in _rows(doc, group) if k in doc["results"] and doc["results"][k]["per_seed"]]
    seeds = common_seeds(doc, [k for _, k in rows])
    if not seeds:
        return []
    if any(len(agg[k]["seeds"]) != len(seeds) for _, k in rows if k in agg):
        agg = aggregate(doc, seeds, keys=[k for _, k in rows])
    lines = [f"All rows on seed{'s' if len(seeds) > 1 else ''} {', '.join(seeds)}.", "",
             "| Variant | At rest (MB) | RAM at query (MB) | Time (ms) | SR all (95% CI) | SR easy | SR hard | SPL | "
             "GDist (m) | SR all, not found = failure |", "|---|---|---|---|---|---|---|---|---|---|"]
    for v, k in rows:
        a = agg.get(k)
        if a is None:
            continue
        lines.append(f"| {v['name']} ({_size(v, a)}) | {_mb(a.get('bytes_at_rest'))} | {_mb(a.get('ram_bytes'))} | "
                     f"{_time(a)} | "
                     f"{_f(a['all']['success_rate'])} {_ci(a)} | {_f(a['easy']['success_rate'])} | "
                     f"{_f(a['hard']['success_rate'])} | {_f(a['all']['spl'])} | {_f(a['all']['gdist_m'])} | "
                     f"{_sr_found(a)} |")
    return lines


def fine_moves_table(doc: dict, agg: dict) -> list[str]:
    """Rows whose fine stage searched the field: where it moved the goal (the paper: "easy always
    closer, hard 90%"), beside the SR; every row on the same seeds."""
    rows = [(v, k) for v in doc["variants"] for k in [v["key"]]
            if v["kind"] == "implicit" and v.get("planner", {}).get("fine") and k in agg
            and agg[k].get("fine_moves")]
    rows = list({k: (v, k) for v, k in rows}.values())
    if not rows:
        return []
    seeds = common_seeds(doc, [k for _, k in rows])
    if any(len(agg[k]["seeds"]) != len(seeds) for _, k in rows):
        agg = aggregate(doc, seeds, keys=[k for _, k in rows])

    def pct(x):
        return "—" if x is None else f"{100 * x:.0f}%"

    lines = [f"All rows on seed{'s' if len(seeds) > 1 else ''} {', '.join(seeds)}. Closer / farther: the goal "
             f"ended more than {100 * MOVE_EPS_M:.0f} cm closer to / farther from the object than the coarse "
             "stage's viewing pose it started from (share of all queries; the rest did not move, or moved "
             "sideways); the fine stage is the field search and, in rows that have it, the approach step "
             "(the paper's rows have none); closer of moved: among the queries whose goal moved at least "
             f"{100 * MOVE_EPS_M:.0f} cm.", "",
             "| Row | Adam steps | lr | λ (/m) | SR easy | SR hard | closer easy | closer hard | farther easy | "
             "farther hard | closer of moved, easy / hard | median travel (m) | max travel (m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    from ..planner_config import PlannerConfig

    d = PlannerConfig()
    for v, k in rows:
        a, p = agg[k], v.get("planner", {})
        fm = a["fine_moves"]
        e, h = fm.get("easy") or {}, fm.get("hard") or {}
        lines.append(f"| {v['name']} | {p.get('refine_steps', d.refine_steps)} | {p.get('refine_lr', d.refine_lr):g} | "
                     f"{p.get('lambda_dist', d.lambda_dist):g} | {_f(a['easy']['success_rate'])} | "
                     f"{_f(a['hard']['success_rate'])} | {pct(e.get('closer'))} | {pct(h.get('closer'))} | "
                     f"{pct(e.get('farther'))} | {pct(h.get('farther'))} | "
                     f"{pct(e.get('closer_of_moved'))} / {pct(h.get('closer_of_moved'))} | "
                     f"{fm['all']['median_travel_m']:.2f} | {fm['all']['max_travel_m']:.2f} |")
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
    "fine": "Ablation: fine stage of this project's default (the approach step along the optical axis; the field search)",
    "paper": "The paper's LAMP: its fine stage swept (Adam steps, learning rate, λ per metre of offset)",
    "prior": "Ablation: prior on the concentration (field retrained per row)",
    "field": "Ablation: field size presets (field retrained per row)",
}


TUNING_SEEDS = (0, 4)
"""Seeds settings were tuned on (seed 0 on every preset; seed 4 on campus: the keyframe memory,
the 'not on this map' calibration) and the baselines' 'found' thresholds are calibrated on."""
WORN_SEEDS = (1, 2, 3)
"""Held-out seeds reported many times while features were added (a gap first seen on them was answered)."""
FRESH_SEEDS = (5, 6, 7)
"""Seeds run once, after the defaults were fixed, never used to choose anything."""


def seeds_sentence(seeds: list[int]) -> str:
    """What the report's seeds are: tuning, held out but worn, or fresh."""
    s = set(int(x) for x in seeds)
    out = ["Settings were tuned on seeds 0 and 4 (seed 0 on every preset, seed 4 on campus)."]
    if s & set(TUNING_SEEDS):
        out.append(f"Seed(s) {', '.join(str(x) for x in sorted(s & set(TUNING_SEEDS)))} of this report were "
                   "tuned on: **not held out**.")
    if s & set(WORN_SEEDS):
        out.append("Seeds 1–3 are held out from tuning but worn: they were reported many times while features "
                   "were added, and the keyframe memory answered a gap first seen on them.")
    if s & set(FRESH_SEEDS):
        out.append("Seeds 5–7 were run once, after the defaults were fixed, and never used to choose anything.")
    return " ".join(out)


def found_sentence(doc: dict) -> str:
    """How ``found`` is decided for the rows without a detector of their own."""
    ft = doc.get("found_thresholds") or {}
    if not ft.get("rows"):
        return ("The baselines have no 'not on this map' detector and no calibration was given for this preset: "
                "their 'found' cells are empty.")
    return (f"The baselines have no detector of their own: their `found` is their best score ≥ a threshold "
            f"calibrated per row on the tuning seeds ({ft.get('source', '?')}: preset {ft.get('preset', '?')}, "
            f"seeds {', '.join(str(x) for x in ft.get('seeds', []))}; a class-balanced logistic regression of "
            "present against absent on the best score, threshold where it gives ½, as the implicit map's "
            "confidence is thresholded at ½). The implicit rows use their own `found` (the calibrated "
            "confidence ≥ 0.5).")


def source_sentence(doc: dict) -> str:
    """The commit the report ran at; for a merged report (``lamp bench merge``), each run's seeds,
    tables and commit."""
    src = doc.get("source") or {}
    runs = [r for r in src.get("runs") or [] if r.get("commit")]
    if len(runs) > 1:
        parts = [f"seed(s) {', '.join(str(x) for x in r.get('seeds', []))} ({', '.join(r.get('groups') or [])}) "
                 f"at {r['commit'][:10]}" + (" with uncommitted changes in lamp_core/" if r.get("dirty") else "")
                 for r in runs]
        return "Runs merged: " + "; ".join(parts) + "."
    if not src.get("commit"):
        return "Commit: not recorded."
    return f"Commit {src['commit'][:10]}" + (" (lamp_core/ had uncommitted changes)." if src.get("dirty") else ".")


def render_markdown(doc: dict, agg: dict, plots: list[str]) -> str:
    mi = doc["machine"]
    seeds = ", ".join(str(s) for s in doc["seeds"])
    bp = doc["bench_preset"]
    si = next(iter(doc["seed_info"].values()), {})
    md = [f"# Paper benchmark — preset `{doc['preset']}`, seeds {seeds}", "",
          f"Machine: {mi['cpu']}, {mi['cores']} core(s) available, torch {mi['torch']} with "
          f"{mi['torch_threads']} thread(s), no GPU. Wall time {doc['wall_s'] / 60:.1f} min. {doc['created']}. "
          + source_sentence(doc), "", *([f"**Note.** {doc['note']}", ""] if doc.get("note") else []),
          "**Simulated sites**: the sensor is the simulated semantic camera (MiniLM text embeddings of what is "
          "in view), not real images. " + seeds_sentence(doc["seeds"]), "",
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
    md += ["", "## Memory at rest and in RAM", ""] + memory_table(doc, agg)
    md += ["", "How this setting differs from the paper's: the sites are simulated (roads on a grid, "
           "buildings as boxes, objects within 6 m of a road) and much smaller than its 1.6 km × 1.8 km city; "
           f"success needs {doc['success_radius_m']:g} m, not 20 m; the sensor mixes MiniLM text embeddings of "
           "what is in view instead of CLIP on photographs; the robot carries 4 cameras 90° apart; the simulated "
           "camera has no pixels, so the image-level grid rows (\"Grid ...\") splat one embedding per image over "
           "its view frustum (CoW style), and the per-object rows (\"Grid (per-object, depth) ...\") stand in "
           "for VLMaps' per-pixel features projected by depth: each visible object's description embedding at "
           "its range (an idealised detector: the exact range to the object's centre, clean embeddings), the "
           "background over the frustum; every method routes on the implicit map's graph or its own sparse graph, not on an occupancy map.",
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
    claims = claims_table(doc, agg)
    if len(claims) > 2:
        md += ["", "## The paper's claims, measured here", "",
               "Each claim reads \"a beats b\". Paired differences of success rate over the same queries "
               "(a − b, on the seeds both rows ran on). Verdict: **yes** if the 95% interval of the "
               "easy-object difference (the paper's headline subset) lies above 0, **no** if it lies below 0, "
               "**tie** if it holds 0. \"paper says\": the sign of the paper's difference (its table has no "
               "intervals; 0 is a tie). The first claim compares with the memory-matched baseline of the "
               "highest SR on easy objects, named in the claim.", ""] + claims
    fm = fine_moves_table(doc, agg)
    if fm:
        md += ["", "## Fine stage: did it move the goal closer? (the paper: easy objects always, hard 90%)",
               ""] + fm
    md += ["", "## Absent targets (queries for things that are not on the site)", "",
           "AUC: the method's best score (or its confidence) as a detector of present against absent "
           "targets (0.5 = no separation). " + found_sentence(doc) + " The last column counts a present "
           "target reported \"not on this map\" as a failure (the usual SR ignores `found`).", ""]
    md += absent_table(doc, agg)
    md += ["", "## Stages", "", "| seed | site (s) | builds | variants total (s) |", "|---|---|---|---|"]
    for s, info in doc["seed_info"].items():
        builds = "; ".join(f"{json.dumps(b['build']) if b['build'] else 'base'}: "
                           + ("cached" if b["cached"] else f"{b['build_s']:.0f} s") for b in info["builds"])
        md.append(f"| {s} | {info['timing']['site_s']:.1f} | {builds} | {info['timing']['total_s']:.0f} |")
    if plots:
        md += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(md) + "\n"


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
