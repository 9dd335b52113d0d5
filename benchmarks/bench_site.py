"""Multi-floor benchmark: the ``building`` site (3 levels, a lift, stairs; simulated sensor).

    python benchmarks/bench_site.py --seeds 1 2 [--work /tmp/lamp-bench-site] [--tune-seed 0]

For each seed: simulate the building, build every level (cached in ``--work``), and run
:func:`lamp_core.evaluate_site.evaluate_site` — every object asked from every level: level-correct
goals, cross-level vs same-level success (goal within R on a right level), SPL and route
length against the free-space route through the lift, and the latency of the 3-level query
against the goal level's own single-level query (a pass of its own). Seed 0 is the tuning seed;
report the others. Writes benchmarks/results/site_building.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from lamp_core.evaluate_site import SiteEvalConfig, evaluate_site
from lamp_core.sim import write_sim
from lamp_core.sim import read_site_truth
from lamp_core.site import build_site, load_site

GOALS = {"large_level_correct": 0.95, "cross_over_same_success": 0.8, "latency_ratio": 2.0}


def one_seed(seed: int, work: Path, cfg: SiteEvalConfig) -> dict:
    sim, bundles = work / f"seed{seed}" / "sim", work / f"seed{seed}" / "bundles"
    t0 = time.perf_counter()
    if not (sim / "truth.json").is_file():
        write_sim(sim, preset="building", seed=seed)
    t1 = time.perf_counter()
    if not (bundles / "site.yaml").is_file():
        build_site(sim, bundles)
    t2 = time.perf_counter()
    site = load_site(bundles)
    st, lt = read_site_truth(sim / "truth.json")
    rep = evaluate_site(site, st, lt, cfg)
    rep.pop("queries")
    rep["timing_s"] = {"simulate": t1 - t0, "build": t2 - t1, "evaluate": time.perf_counter() - t2}
    return rep


def _row(seed, rep) -> str:
    g = rep["groups"]
    lat = rep["latency_ms"]
    cells = [f"{seed}"]
    for size in ("large", "small"):
        cells += [f"{g[size]['same']['level_correct']:.1%}", f"{g[size]['cross']['level_correct']:.1%}",
                  f"{g[size]['same']['success_rate']:.1%}", f"{g[size]['cross']['success_rate']:.1%}",
                  f"{g[size]['cross_over_same_success']:.2f}"]
    cells += [f"{g['all']['cross']['spl']:.3f}", f"{g['all']['cross']['route_ratio_median']:.2f}",
              f"{lat['site_median']:.1f} / {lat['single_level_median']:.1f} ({lat['ratio']:.2f}x)"]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--work", default="/tmp/lamp-bench-site")
    ap.add_argument("--queries-per-object", type=int, default=2)
    ap.add_argument("--starts", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "site_building"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = SiteEvalConfig(queries_per_object=args.queries_per_object, starts_per_level=args.starts)
    reps = {s: one_seed(s, Path(args.work), cfg) for s in args.seeds}
    held = [r for s, r in reps.items() if s != 0] or list(reps.values())  # seed 0 is the tuning seed
    large_lc = [np.mean([r["groups"]["large"][k]["level_correct"] for k in ("same", "cross")]) for r in held]
    summary = {
        "held_out_seeds": [s for s in reps if s != 0],
        "large_level_correct_mean": float(np.mean(large_lc)),
        "large_cross_over_same_success_mean": float(np.mean([r["groups"]["large"]["cross_over_same_success"]
                                                             for r in held])),
        "latency_ratio_mean": float(np.mean([r["latency_ms"]["ratio"] for r in held])),
        "goals": GOALS,
    }
    out = {"preset": "building", "seeds": args.seeds, "tuning_seed": 0, "config": vars(args),
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": args.threads},
           "simulated": True, "summary": summary, "per_seed": reps}
    Path(args.out + ".json").write_text(json.dumps(out, indent=1, default=float))
    lines = ["# Multi-floor benchmark: the `building` site (simulated sensor)", "",
             f"Seeds {args.seeds} (held out; seed 0 tuned), {args.queries_per_object} phrasings per object, "
             f"{args.starts} starts per level, R = {next(iter(reps.values()))['success_radius_m']} m, "
             f"torch threads {args.threads}, {os.cpu_count()} CPUs (shared).", "",
             "| seed | large level ok (same) | large level ok (cross) | large success (same) | large success "
             "(cross) | large cross/same | small level ok (same) | small level ok (cross) | small success (same) | "
             "small success (cross) | small cross/same | SPL (cross, all) | l/l* median (cross) | latency ms "
             "site / one level |",
             "|" + "---|" * 14]
    lines += [_row(s, r) for s, r in reps.items()]
    lines += ["", f"Held-out seeds {summary['held_out_seeds']}. Large objects, level-correct (mean, same + cross): "
                  f"{summary['large_level_correct_mean']:.1%} (goal >= 95%); cross/same success "
                  f"{summary['large_cross_over_same_success_mean']:.2f} (goal >= 0.80); 3-level latency / one level "
                  f"{summary['latency_ratio_mean']:.2f}x (goal <= 2x)."]
    Path(args.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
