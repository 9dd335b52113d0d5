"""Tuning the fine stage's approach step on a tuning seed: how far the goal moves along its camera's
optical axis (``PlannerConfig.approach_m``), against the coarse pose and the field-based searches.

For a built bundle and its capture (simulated, with ``truth.json``), every present query (each
object's first two phrasings × 3 starts, as ``lamp bench paper``) is answered with each row's
planner options. One more row lets the field choose the distance: the coarse pose is moved
0, 0.5, …, 3 m along its optical axis (kept within 2 m of a visited position) and the position of
best cosine to the goal wins.

    python benchmarks/tune_approach.py --capture CAP --bundle BUNDLE --name campus_seed0

Writes ``benchmarks/results/approach_<name>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROWS: list[tuple[str, dict]] = [
    ("coarse pose (approach 0 m)", {"approach_m": 0.0}),
    ("approach 1 m", {"approach_m": 1.0}),
    ("approach 2 m (default)", {}),
    ("approach 3 m (kept within 2 m of visited)", {"approach_m": 3.0}),
    ("approach 3 m, within 3 m of visited", {"approach_m": 3.0, "max_offset_from_visited_m": 3.0}),
    ("field search (sampled), approach 0 m", {"fine": True, "approach_m": 0.0}),
    ("field search (sampled), approach 2 m", {"fine": True}),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path, required=True)
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    from lamp_core.threads import apply_threads, choose_threads

    apply_threads(choose_threads("bench", args.threads))
    from lamp_core.bundle import load_bundle
    from lamp_core.encoders import get_encoder
    from lamp_core.evaluate import Scorer, summarize, truth_starts
    from lamp_core.planner import PlannerConfig

    truth = json.loads((args.capture / "truth.json").read_text())
    m = load_bundle(args.bundle)
    planner = m.planner
    enc = get_encoder(m.meta["encoder"])
    starts, start_poses = truth_starts(truth, 3)
    scorer = Scorer(truth, starts)
    queries = [(obj, enc.embed_text([text])[0]) for obj in truth["objects"] for text in obj["queries"][:2]]

    def run(cfg: PlannerConfig, ray: bool = False) -> dict:
        scored, t = [], 0.0
        for obj, z in queries:
            for si, sp in enumerate(start_poses):
                t0 = time.perf_counter()
                r = planner.query(z, sp, cfg)
                g, length = r.goal_pose, r.length_m
                if ray:
                    steps = np.arange(0.0, 3.01, 0.5)
                    cands = np.stack([planner.approach_view(g, cfg.replace(approach_m=float(d))) for d in steps])
                    j = int(np.argmax(planner._scores([cands], [z])[0]))
                    length += float(np.linalg.norm(cands[j, :2] - g[:2]))
                    g = cands[j]
                t += time.perf_counter() - t0
                scored.append(scorer.score(obj, si, g[:2], length))
        return {"ms_per_query": 1e3 * t / len(scored), **summarize(scored)}

    rows = []
    for name, opts in ROWS:
        rows.append({"name": name, "planner": opts, **run(PlannerConfig(**opts))})
    rows.append({"name": "field picks the distance along the axis (0–3 m)", "planner": {"approach_m": 0.0},
                 **run(PlannerConfig(approach_m=0.0), ray=True)})
    for r in rows:
        print(f"{r['name']}: easy SR {r['easy']['success_rate']:.3f} GDist {r['easy']['median_gdist_m']:.2f} | "
              f"hard SR {r['hard']['success_rate']:.3f} GDist {r['hard']['median_gdist_m']:.2f} | "
              f"{r['ms_per_query']:.1f} ms",
              flush=True)

    args.out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"name": args.name, "capture": str(args.capture), "bundle": str(args.bundle),
            "queries": len(queries) * len(start_poses), "success_radius_m": truth["success_radius_m"]}
    (args.out_dir / f"approach_{args.name}.json").write_text(json.dumps({**meta, "rows": rows}, indent=2))
    lines = [f"# Fine stage: the approach step — tuning on `{args.name}`", "",
             f"Bundle `{args.bundle}`, {meta['queries']} present queries (first two phrasings × 3 starts; "
             f"simulated sensor), success within {meta['success_radius_m']} m. GDist: distance from the final goal "
             "to the object's centre, median over successes. Time: one query in process, goal embedding given, "
             "one thread.", "",
             "| fine stage | SR easy | SPL easy | median GDist easy (m) | SR hard | SPL hard | median GDist hard (m) "
             "| ms / query |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        e, h = r["easy"], r["hard"]
        f = [("—" if x is None else f"{x:.2f}") for x in (e["median_gdist_m"], h["median_gdist_m"])]
        lines.append(f"| {r['name']} | {e['success_rate']:.1%} | {e['spl']:.3f} | {f[0]} | {h['success_rate']:.1%} | "
                     f"{h['spl']:.3f} | "
                     f"{f[1]} | {r['ms_per_query']:.1f} |")
    (args.out_dir / f"approach_{args.name}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out_dir / f'approach_{args.name}.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
