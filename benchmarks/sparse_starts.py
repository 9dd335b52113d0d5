"""Starts on a sparse map: are queries from poses the robot drove accepted, and how long are the
coarse and fine paths?

Takes a capture and the bundle built from it (for example with ``lamp build CAP --nodes 300``),
draws starts from the capture's own poses (every start lies on a road the robot drove) and asks
the simulator's goal texts from them with default options through ``lamp_core.query.run_query``
(what ``POST /v1/query`` runs). Reports, for the same starts:

* how many the previous rule (distance to the nearest graph *node* ≤ 25 m) would have refused;
* how many are refused now (distance to the driven graph: nodes, edge polylines, kept traversal);
* fine-path lengths (the step from the graph's point nearest the goal to the goal) and answer bytes.

    python benchmarks/sparse_starts.py --capture CAP --bundle B --name campus7_n300 [--starts 84]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lamp_core.bundle import load_bundle  # noqa: E402
from lamp_core.capture import read_capture  # noqa: E402
from lamp_core.errors import QueryError  # noqa: E402
from lamp_core.geometry import yaw_from_camera_quat  # noqa: E402
from lamp_core.query import DEFAULT_MAX_START_DISTANCE_M, run_query  # noqa: E402
from lamp_core.threads import apply_threads, choose_threads  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", type=Path, required=True)
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--starts", type=int, default=84)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    apply_threads(choose_threads("bench", 1))
    cap = read_capture(args.capture)
    truth = json.loads((args.capture / "truth.json").read_text())
    m = load_bundle(args.bundle)
    rng = np.random.default_rng(args.seed)
    rows = rng.choice(len(cap.poses), size=min(args.starts, len(cap.poses)), replace=False)
    texts = [o["queries"][0] for o in truth["objects"] if o.get("queries")]
    nodes_xy = np.asarray(m.graph.poses)[:, :2]
    out = []
    t0 = time.perf_counter()
    for i, r in enumerate(rows):
        p = np.asarray(cap.poses[r], dtype=np.float64)
        start = {"level_name": m.level, "position": {"x": float(p[0]), "y": float(p[1]), "z": 0.0},
                 "yaw": float(yaw_from_camera_quat(p[3:]))}
        node_d = float(np.linalg.norm(nodes_xy - p[:2], axis=1).min())
        rec = {"row": int(r), "nearest_node_m": round(node_d, 2),
               "refused_before": node_d > DEFAULT_MAX_START_DISTANCE_M}
        try:
            a = run_query(m, {"goal": {"text": texts[i % len(texts)]}, "start": start})
            rec.update(refused_now=False, distance_to_graph_m=round(a["start"]["distance_to_graph_m"], 3),
                       coarse_m=round(a["coarse_path"]["length_m"], 2), fine_m=round(a["fine_path"]["length_m"], 3),
                       bytes=len(orjson.dumps(a)))
        except QueryError as e:
            rec.update(refused_now=True, code=e.code, message=str(e))
        out.append(rec)
    secs = time.perf_counter() - t0
    ok = [r for r in out if not r["refused_now"]]
    fine = [r["fine_m"] for r in ok]
    size = [r["bytes"] for r in ok]
    res = {
        "name": args.name, "capture": str(args.capture), "bundle": str(args.bundle), "graph_nodes": len(nodes_xy),
        "capture_poses": len(cap.poses), "starts": len(out), "seconds": round(secs, 1),
        "refused_before": sum(r["refused_before"] for r in out), "refused_now": sum(r["refused_now"] for r in out),
        "nearest_node_m": {"median": statistics.median(r["nearest_node_m"] for r in out),
                           "max": max(r["nearest_node_m"] for r in out)},
        "fine_m": {"median": statistics.median(fine), "max": max(fine)} if fine else None,
        "answer_bytes": {"median": int(statistics.median(size)), "max": max(size)} if size else None,
        "rows": out,
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"sparse_starts_{args.name}.json").write_text(json.dumps(res, indent=1))
    md = [f"# Starts on a sparse map — `{args.name}`", "",
          f"`python benchmarks/sparse_starts.py --capture {args.capture} --bundle {args.bundle} --name {args.name}`: "
          f"{len(out)} starts drawn from the capture's {len(cap.poses)} poses (seed {args.seed}), one goal text each, "
          f"default options, on a graph of {len(nodes_xy)} nodes.", "",
          "| | refused (START_OFF_MAP) |", "|---|---:|",
          f"| previous rule: nearest graph node > 25 m | {res['refused_before']} of {len(out)} |",
          f"| now: nearest driven point (nodes, edges, traversal) > 25 m | {res['refused_now']} of {len(out)} |", "",
          f"Distance from the starts to the nearest node: median {res['nearest_node_m']['median']:.1f} m, "
          f"max {res['nearest_node_m']['max']:.1f} m."]
    if fine:
        md += [f"Fine path (graph point nearest the goal -> goal): median {res['fine_m']['median']:.2f} m, "
               f"max {res['fine_m']['max']:.2f} m. Answer bytes (lean, default): median "
               f"{res['answer_bytes']['median'] / 1e3:.1f} KB, max {res['answer_bytes']['max'] / 1e3:.1f} KB."]
    (args.out_dir / f"sparse_starts_{args.name}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
