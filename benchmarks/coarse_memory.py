"""Resident memory of a loaded level and the coarse stage's answers, exact vs lean (issue 24).

One bundle and the simulator's truth of its site: the planner is built with each coarse form
(``--forms``: ``exact`` = float32 caches, ``sketch<r>`` = the int8 sketch on r dimensions with the
field re-ranking its best rows, ``head`` = whatever the code checked out builds by default, for a
"before" run from another commit), then every present query of the truth (``--queries-per-object``
phrasings, ``--starts`` starts) and every absent one is answered with the default options. Reported
per form: the bytes the planner holds (``lamp_core.baselines.ram_nbytes``: every array, tree, module
weight it answers with) against the bundle's served bytes at rest, the coarse index's bytes, build
time, success rate (the benchmark's Scorer: within the truth's success radius), the coarse stage's
time (wall and this process's CPU per query) and, against the first form, how many answers differ
(goal node, goal pose, top-k candidate nodes, ``found``).

    python benchmarks/coarse_memory.py --bundle B --capture CAP --forms exact,sketch32 --out benchmarks/results/coarse_memory_campus
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time
from pathlib import Path

import numpy as np
import torch

from lamp_core import coarse_index
from lamp_core.baselines import ram_nbytes
from lamp_core.bundle import load_bundle
from lamp_core.encoders import get_encoder
from lamp_core.evaluate import Scorer, truth_starts
from lamp_core.lampmap import LampMap
from lamp_core.planner import PlannerConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--capture", required=True, help="the simulated capture (its truth.json)")
    ap.add_argument("--forms", default="exact,sketch32")
    ap.add_argument("--starts", type=int, default=3)
    ap.add_argument("--queries-per-object", type=int, default=2)
    ap.add_argument("--out", default=None, help="write OUT.json and OUT.md")
    ap.add_argument("--label", default="")
    args = ap.parse_args()
    torch.set_num_threads(1)


    m = load_bundle(args.bundle)
    DEFAULT_MOST = coarse_index.RERANK_MOST
    truth = json.loads((Path(args.capture) / "truth.json").read_text())
    starts, start_poses = truth_starts(truth, args.starts)
    scorer = Scorer(truth, starts)
    present = [(o, q) for o in truth["objects"] for q in o["queries"][: args.queries_per_object]]
    absent = [q for a in truth.get("absent_queries", []) for q in a["queries"]]
    enc = get_encoder(m.encoder_id)
    Z = np.asarray(enc.embed_text([q for _, q in present] + absent), dtype=np.float32)
    served = int(m.meta["served_bytes"])
    results, ref = [], None
    for form in args.forms.split(","):
        if form == "head":
            cfg = PlannerConfig()
        elif form == "exact":
            cfg = PlannerConfig().replace(coarse_sketch_dims=0)
        else:  # sketch<r>[x<most>]: r dimensions, at most <most> rows re-ranked a goal (default the module's)
            r, _, most = form.removeprefix("sketch").partition("x")
            cfg = PlannerConfig().replace(coarse_sketch_dims=int(r))
            coarse_index.RERANK_MOST = int(most) if most else DEFAULT_MOST
        # path: the planner's cache file beside the bundle, as the service loads it (the re-rank reads its rows)
        lm = LampMap(m.meta, m.field, m.graph, traversal=m.traversal, keyframes=m.keyframes, atoms=m.atoms,
                     planner_config=cfg, path=m.path)
        t = time.perf_counter()
        pl = lm.planner
        build_s = time.perf_counter() - t
        ix = getattr(pl, "index", None)
        ram = int(ram_nbytes(pl))
        rows, answers, wall, cpu, rer, cert = [], [], [], [], [], []
        items = [(z, start_poses[si], obj, si) for (obj, _), z in zip(present, Z) for si in range(len(starts))]
        items += [(z, start_poses[0], None, 0) for z in Z[len(present):]]
        for z, sp, obj, si in items:
            c0 = time.process_time()
            res = pl.query(z, sp)
            cpu.append((time.process_time() - c0) * 1e3)
            wall.append(res.timing_ms["coarse"])
            answers.append({"goal_node": int(res.goal_node), "goal": np.round(res.goal_pose, 6).tolist(),
                            "cands": [int(c.node) for c in res.candidates], "found": bool(res.found)})
            if obj is not None:
                rows.append(scorer.score(obj, si, res.goal_pose[:2], res.length_m)["success"])
            if ix is not None and ix.mode == "sketch":
                zz = (z / np.linalg.norm(z)).astype(np.float32)[:, None]
                sc = pl.coarse_scores(zz, [pl.config])
                rer.append(sc.reranked[0])
                cert.append(sc.certified[0])
        diff = None
        if ref is not None:
            diff = {k: int(sum(a[k] != b[k] for a, b in zip(ref, answers))) for k in ("goal_node", "goal", "cands", "found")}
            diff["any"] = int(sum(a != b for a, b in zip(ref, answers)))
        ref = ref or answers
        r = {"form": form, "planner_ram_bytes": ram, "served_bytes": served, "ratio": ram / served,
             "coarse_index_bytes": ix.nbytes() if ix is not None else None,
             "build_s": build_s, "sr": float(np.mean(rows)), "present": len(rows), "absent": len(absent),
             "query_cpu_ms_p50": float(np.median(cpu)), "coarse_wall_ms_p50": float(np.median(wall)),
             "reranked_rows_p50": float(np.median(rer)) if rer else None, "reranked_rows_max": max(rer) if rer else None,
             "certified": float(np.mean(cert)) if cert else None, "answers_differing_from_first": diff}
        results.append(r)
        print(json.dumps(r))
        del lm, pl
    doc = {"bundle": args.bundle, "capture": args.capture, "label": args.label,
           "nodes": int(m.graph.num_nodes), "served_bytes": served, "results": results,
           "machine": {"python": platform.python_version(), "torch_threads": torch.get_num_threads(),
                       "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".json").write_text(json.dumps(doc, indent=1))
        print(f"wrote {out.with_suffix('.json')}")


if __name__ == "__main__":
    main()
