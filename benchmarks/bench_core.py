"""Core benchmark: simulate a site, build its map, time queries, evaluate against truth.

    python benchmarks/bench_core.py --preset small [--seed 0] [--work /tmp/lamp-bench]

Writes benchmarks/results/core_<preset>.json and .md: simulation and build time, bundle
size, query latency p50/p95 (text embedding included), and the eval table (success, SPL,
GDist; easy = large objects, hard = small) for the implicit map, the implicit map without
its fine stage, and the explicit node baseline with the same sparse nodes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch

from lamp_core.build import BuildConfig, build_map
from lamp_core.bundle import load_bundle
from lamp_core.capture import read_capture
from lamp_core.evaluate import EvalConfig, evaluate, format_table
from lamp_core.sim import write_sim


def dir_bytes(p: Path) -> dict[str, int]:
    return {f.name: f.stat().st_size for f in sorted(p.iterdir()) if f.is_file()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="/tmp/lamp-bench")
    ap.add_argument("--queries-per-object", type=int, default=2)
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--reuse", action="store_true", help="reuse an existing capture/bundle in --work")
    args = ap.parse_args()
    work = Path(args.work) / args.preset
    work.mkdir(parents=True, exist_ok=True)
    cap_dir, bundle_dir = work / "capture", work / "bundle"
    res: dict = {"preset": args.preset, "seed": args.seed, "torch_threads": torch.get_num_threads(),
                 "cpu_count": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version()}

    t = time.perf_counter()
    if not (args.reuse and (cap_dir / "truth.json").exists()):
        write_sim(cap_dir, preset=args.preset, seed=args.seed)
    res["sim_s"] = time.perf_counter() - t
    cap = read_capture(cap_dir)
    res["capture_poses"] = len(cap)
    t = time.perf_counter()
    if not (args.reuse and (bundle_dir / "bundle.json").exists()):
        _, report = build_map(cap, BuildConfig.preset(args.preset), bundle_dir, progress=False, with_baseline=True)
        res["build"] = {"timing": report["timing"], "training": report["training"], "graph": report["graph"]}
    res["build_s"] = time.perf_counter() - t
    prev_path = Path(__file__).parent / "results" / f"core_{args.preset}.json"
    if args.reuse and "build" not in res and prev_path.exists():
        # Reused capture and bundle: keep the timings of the run that made them.
        prev = json.loads(prev_path.read_text())
        for k in ("sim_s", "build_s", "build"):
            if k in prev:
                res[k] = prev[k]
        res["reused_build"] = True
    res["bundle_bytes"] = dir_bytes(bundle_dir)
    m = load_bundle(bundle_dir)
    truth = json.loads((cap_dir / "truth.json").read_text())
    rep = evaluate(m, truth, EvalConfig(queries_per_object=args.queries_per_object, starts=args.starts))
    res["eval"] = rep
    table = format_table(rep)
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / f"core_{args.preset}.json").write_text(json.dumps(res, indent=2, default=float))
    md = [f"# Core benchmark — preset `{args.preset}` (seed {args.seed})", "",
          f"Machine: {res['cpu_count']} CPU cores ({res['machine']}), torch threads {res['torch_threads']}. "
          "Simulated site: the sensor is the simulated semantic camera (MiniLM text embeddings), not real images.",
          "", f"- capture poses: {res['capture_poses']}",
          f"- simulate: {res['sim_s']:.1f} s; build (train + graph + sampling + save): {res['build_s']:.1f} s",
          f"- bundle files (bytes): {res['bundle_bytes']}", "", table, ""]
    (out / f"core_{args.preset}.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
