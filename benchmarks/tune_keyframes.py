"""Tuning the keyframe memory on a tuning seed: how many worst-fitted poses, and which margin.

For a built bundle and its capture (simulated, with ``truth.json``), the field is evaluated at
every capture pose (``lamp_core.keyframes.field_fit``); for each keyframe count ``M`` the ``M``
worst-fitted poses join the planner (``Planner(keyframes=...)``), and every present query
(each object's first two phrasings × 3 starts, as ``lamp bench paper``) is answered with
``keyframe_margin`` in ``--margins``; the coarse stage only (the default). ``M = all`` with
margin ``-inf`` is the dense node map (every capture embedding, no field).

    python benchmarks/tune_keyframes.py --capture CAP --bundle BUNDLE --name campus_seed0

Writes ``benchmarks/results/keyframes_<name>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path, required=True)
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--fractions", default="0,0.0025,0.005,0.01,0.02,0.04,0.08,1")
    ap.add_argument("--margins", default="-0.05,0,0.05")
    ap.add_argument("--planner", default="{}", help="JSON of further PlannerConfig fields for every row "
                                                    "(e.g. the splat region)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    from lamp_core.threads import apply_threads, choose_threads

    apply_threads(choose_threads("bench", args.threads))
    from lamp_core.bundle import load_bundle
    from lamp_core.capture import read_capture
    from lamp_core.encoders import get_encoder, normalize_rows
    from lamp_core.evaluate import Scorer, truth_starts
    from lamp_core.keyframes import field_fit, select_keyframes
    from lamp_core.lampmap import LampMap
    from lamp_core.planner import PlannerConfig

    truth = json.loads((args.capture / "truth.json").read_text())
    base = load_bundle(args.bundle)
    cap = read_capture(args.capture, require_embeddings=True)
    emb = normalize_rows(cap.embeddings)
    fit = field_fit(base.field, cap.poses, emb)
    enc = get_encoder(base.encoder_id)
    starts, start_poses = truth_starts(truth, 3)
    scorer = Scorer(truth, starts)
    queries = [(obj, text, enc.embed_text([text])[0]) for obj in truth["objects"] for text in obj["queries"][:2]]
    fractions = [float(f) for f in args.fractions.split(",")]
    margins = [float(m) for m in args.margins.split(",")]
    rows = []

    def run(keyframes, cfg: PlannerConfig) -> dict:
        m = LampMap(base.meta, base.field, base.graph, traversal=base.traversal, path=base.path, atoms=base.atoms,
                    keyframes=keyframes, planner_config=cfg)
        scored = []
        for obj, _, z in queries:
            for si, sp in enumerate(start_poses):
                r = m.query(z, sp)
                scored.append(scorer.score(obj, si, r.goal_pose[:2], r.length_m))
        out = {}
        for cls, key in (("large", "easy"), ("small", "hard")):
            s = [x for x in scored if x["size_class"] == cls]
            ok = [x for x in s if x["success"]]
            out[key] = {"sr": float(np.mean([x["success"] for x in s])) if s else None,
                        "median_gdist_m": float(np.median([x["dist"] for x in ok])) if ok else None, "n": len(s)}
        return out

    for f in fractions:
        count = int(round(f * len(cap.poses)))
        idx = select_keyframes(fit, count)
        kf = (cap.poses[idx], emb[idx]) if count else None
        for mg in (margins if count else [0.0]) + ([-1e9] if f >= 1 else []):
            res = run(kf, PlannerConfig(keyframe_margin=mg, **json.loads(args.planner)))
            rows.append({"fraction": f, "keyframes": count, "bytes_fp16": count * (cap.poses.shape[1] * 4 + emb.shape[1] * 2 + 2),
                         "margin": mg, **res})
            print(f"keyframes {count:6d} ({f:.2%}) margin {mg:+.2f}: easy {res['easy']['sr']:.3f} "
                  f"hard {res['hard']['sr']:.3f}", flush=True)

    args.out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"name": args.name, "planner": json.loads(args.planner), "capture": str(args.capture), "bundle": str(args.bundle), "poses": len(cap.poses),
            "fit_cos": {"mean": float(fit.mean()), "q01": float(np.quantile(fit, 0.01)),
                        "q05": float(np.quantile(fit, 0.05)), "median": float(np.median(fit))},
            "queries": len(queries) * len(start_poses), "field_bytes": int(base.meta["sizes"]["field.safetensors"])}
    (args.out_dir / f"keyframes_{args.name}.json").write_text(json.dumps({**meta, "rows": rows}, indent=2))
    lines = [f"# Keyframe memory — tuning on `{args.name}`", "",
             f"Bundle `{args.bundle}` (field {meta['field_bytes'] / 1e6:.2f} MB), capture of {meta['poses']} poses "
             f"(simulated sensor); field fit (cosine of the field's mean direction to each pose's embedding): mean "
             f"{meta['fit_cos']['mean']:.3f}, 1% quantile {meta['fit_cos']['q01']:.3f}, 5% {meta['fit_cos']['q05']:.3f}. "
             f"{meta['queries']} present queries (first two phrasings × 3 starts), coarse stage only, success within "
             f"{truth['success_radius_m']} m; planner options {args.planner}. Keyframes: the worst-fitted poses; a keyframe is the goal when its "
             "cosine to the goal beats the field's best coarse score by more than the margin. Margin −inf with "
             "every pose = the dense node map (no field).", "",
             "| keyframes | share of poses | bytes (fp16) | margin | SR easy | SR hard | median GDist easy (m) "
             "| median GDist hard (m) |", "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        mg = "−inf" if r["margin"] <= -1e8 else f"{r['margin']:+.2f}"
        g = [r[k]["median_gdist_m"] for k in ("easy", "hard")]
        lines.append(f"| {r['keyframes']} | {r['fraction']:.2%} | {r['bytes_fp16'] / 1e6:.2f} MB | {mg} | "
                     f"{r['easy']['sr']:.1%} | {r['hard']['sr']:.1%} | "
                     + " | ".join("—" if x is None else f"{x:.2f}" for x in g) + " |")
    (args.out_dir / f"keyframes_{args.name}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out_dir / f'keyframes_{args.name}.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
