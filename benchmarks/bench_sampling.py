"""Graph sampling comparison: LAMP's score (view coverage + κ + semantic sensitivity) against
Random Node, Random Degree Node, Random Walk and Forest Fire, at the same node count.

    python benchmarks/bench_sampling.py --work /tmp/lamp-bench --preset small [--nodes 600]

Reuses the capture and bundle of ``bench_core.py`` (same ``--work``): the field is trained
once; only the sampled graph changes. Writes benchmarks/results/sampling_<preset>.md/.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lamp_core.bundle import load_bundle
from lamp_core.capture import read_capture
from lamp_core.evaluate import EvalConfig, evaluate
from lamp_core.graph import GraphConfig, build_graph
from lamp_core.lampmap import LampMap
from lamp_core.sampling import METHODS, SamplingConfig, sample_graph


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="small")
    ap.add_argument("--work", default="/tmp/lamp-bench")
    ap.add_argument("--nodes", type=int, default=None, help="default: the bundle's node count")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    work = Path(args.work) / args.preset
    cap = read_capture(work / "capture")
    base = load_bundle(work / "bundle")
    truth = json.loads((work / "capture" / "truth.json").read_text())
    full = build_graph(cap.poses, cap.steps, GraphConfig(**base.meta.get("graph_config", {})))
    if not full.is_connected():
        full = full.largest_component()
    k = args.nodes or base.graph.num_nodes
    rows = {}
    for method in METHODS:
        t = time.perf_counter()
        g = sample_graph(full, base.field, SamplingConfig(method=method, n_nodes=k, seed=args.seed))
        secs = time.perf_counter() - t
        m = LampMap(base.meta, base.field, g, explicit=cap.embeddings[g.source_index], traversal=base.traversal)
        rep = evaluate(m, truth, EvalConfig(ablations=False))
        rows[method] = {"sample_s": secs, "nodes": g.num_nodes, "edges": g.num_edges,
                        "implicit": rep["methods"]["implicit"], "explicit": rep["methods"]["explicit"]}
        print(method, json.dumps(rows[method]["implicit"]["all"]), flush=True)
    out = Path(__file__).parent / "results"
    (out / f"sampling_{args.preset}.json").write_text(json.dumps(rows, indent=2, default=float))

    def pct(v):
        return "—" if v is None else f"{100 * v:.1f}%"

    md = [f"# Graph sampling comparison — `{args.preset}` site, {k} nodes of {full.num_nodes}", "",
          "Same trained field; only the sampled graph differs. Success within the truth file's radius "
          f"({truth['success_radius_m']} m); easy = large objects, hard = small. Simulated sensor.", "",
          "| sampling | implicit all | implicit easy | implicit hard | implicit SPL | explicit all | explicit hard | sampling time (s) |",
          "|---|---|---|---|---|---|---|---|"]
    for method, r in rows.items():
        im, ex = r["implicit"], r["explicit"]
        md.append(f"| {method} | {pct(im['all']['success_rate'])} | {pct(im['easy']['success_rate'])} | "
                  f"{pct(im['hard']['success_rate'])} | {im['all']['spl']:.2f} | {pct(ex['all']['success_rate'])} | "
                  f"{pct(ex['hard']['success_rate'])} | {r['sample_s']:.2f} |")
    (out / f"sampling_{args.preset}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
