"""Map-quality tuning on the tuning seed (seed 0): field encodings × fine-stage settings.

Builds each field variant on one simulated site (seed 0 only: held-out seeds are for
`lamp bench paper`), then asks every object's query phrasings from the truth file's starts
with each planner variant, and reports success (easy = large, hard = small objects), the
median goal distance over successes, query time, and the dense explicit node baseline (every
capture embedding kept) on the same queries. The defaults of `lamp_core.field.FIELD_PRESETS`,
`lamp_core.build.BUILD_PRESETS` and `lamp_core.planner.PlannerConfig` cite this output.

    python benchmarks/tune_map_quality.py --preset small --work /tmp/lamp-tune --out benchmarks/results/tune_small_seed0
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

FIELDS = {
    "pe-small (4x256 NeRF PE)": {"field_preset": "small"},
    "pe-default (8x256 NeRF PE)": {"field_preset": "default"},
    "grid-h128 (hash grid 16..1 m + 3x128)": {"field_preset": "grid", "field_overrides": {"hidden": 128}},
    "grid (hash grid 16..1 m + 3x256)": {"field_preset": "grid"},
    "grid-fine (hash grid 16..0.5 m 10 levels + 3x256)": {"field_preset": "grid",
                                                           "field_overrides": {"grid_finest_m": 0.5, "grid_levels": 10}},
}
PLANS = {
    "coarse only": {"fine": False},
    "sampled fine (96 x rig headings r 4 m)": {"fine": True, "refine_steps": 0},
    "sampled + Adam (15 steps λ 5/m)": {"fine": True, "refine_steps": 15, "lambda_dist": 5.0},
    "sampled + Adam (15 steps λ 0.5/m lr 0.3)": {"fine": True, "refine_steps": 15, "lambda_dist": 0.5,
                                                  "refine_lr": 0.3},
    "coarse + splat region (2 m cells r 10 m)": {"fine": False, "load": {"coarse_splat_cell_m": 2.0,
                                                                       "coarse_splat_range_m": 10.0}},
}
"""Planner variants; ``load`` holds load-time settings (the planner's caches are rebuilt)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="/tmp/lamp-tune")
    ap.add_argument("--out", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--fields", default=",".join(FIELDS), help="comma-separated names of FIELDS to build")
    ap.add_argument("--plans", default=",".join(PLANS), help="comma-separated names of PLANS to ask")
    ap.add_argument("--bundle", action="append", default=[], metavar="FIELD=DIR",
                    help="use this already built bundle (same build preset + field) instead of building")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    from lamp_core.build import BuildConfig, build_map
    from lamp_core.bundle import load_bundle
    from lamp_core.capture import read_capture
    from lamp_core.encoders import get_encoder
    from lamp_core.geometry import camera_quat_from_yaw
    from lamp_core.sim import write_sim

    work = Path(a.work) / f"{a.preset}-seed{a.seed}"
    cap_dir = work / "capture"
    if not (cap_dir / "truth.json").exists():
        write_sim(cap_dir, preset=a.preset, seed=a.seed)
    cap = read_capture(cap_dir)
    truth = json.loads((cap_dir / "truth.json").read_text())
    R = float(truth["success_radius_m"])
    emb = cap.embeddings / np.linalg.norm(cap.embeddings, axis=1, keepdims=True)
    starts = [np.asarray(s, float) for s in truth["starts"][:3]]
    sps = [np.concatenate([s[:3], camera_quat_from_yaw(s[3] if len(s) > 3 else 0.0)]) for s in starts]
    queries = [(o, q) for o in truth["objects"] for q in o["queries"][:2]]
    enc = get_encoder(cap.encoder)
    Z = enc.embed_text([q for _, q in queries])
    results: dict = {"preset": a.preset, "seed": a.seed, "success_radius_m": R, "queries": len(queries) * len(sps),
                     "fields": {}, "dense_explicit": {}}

    def summarise(rows):
        out = {}
        for cls, name in (("large", "easy"), ("small", "hard")):
            rr = [r for r in rows if r[0] == cls]
            ok = [r[2] for r in rr if r[1]]
            out[name] = {"sr": float(np.mean([r[1] for r in rr])), "median_gdist_m": float(np.median(ok)) if ok else None}
        return out

    dense_rows = []
    for (o, _), z in zip(queries, Z):
        i = int(np.argmax(emb @ z))
        d = float(np.linalg.norm(cap.poses[i, :2] - np.asarray(o["center"][:2])))
        dense_rows += [(o["size_class"], d <= R, d)] * len(sps)
    results["dense_explicit"] = {**summarise(dense_rows), "bytes": int(emb.shape[0] * emb.shape[1] * 4)}

    given = dict(b.split("=", 1) for b in a.bundle)
    for fname in a.fields.split(","):
        spec = dict(FIELDS[fname])
        bdir = Path(given[fname]) if fname in given else \
            work / ("bundle-" + "".join(c if c.isalnum() else "-" for c in fname.split(" ")[0]))
        base = BuildConfig.preset(a.preset)
        cfg = replace(base, field_preset=spec["field_preset"], field_overrides=spec.get("field_overrides", {}))
        t0 = time.perf_counter()
        if not (bdir / "bundle.json").exists():
            build_map(cap, cfg, bdir, progress=False)
        build_s = time.perf_counter() - t0
        m = load_bundle(bdir)
        _ = m.planner
        entry = {"build_s": build_s, "field_bytes": int((bdir / "field.safetensors").stat().st_size),
                 "val_mean_cos": m.meta["training"]["val_mean_cos"], "plans": {}}
        from lamp_core.planner import PlannerConfig

        for pname in a.plans.split(","):
            opts = dict(PLANS[pname])
            m._planner_config = PlannerConfig(**opts.pop("load", {}))
            m._planner = None
            _ = m.planner  # load-time caches outside the timings
            rows, times = [], []
            for (o, _), z in zip(queries, Z):
                c = np.asarray(o["center"][:2])
                for sp in sps:
                    t = time.perf_counter()
                    r = m.query(z, sp, **opts)
                    times.append((time.perf_counter() - t) * 1e3)
                    d = float(np.linalg.norm(r.goal_pose[:2] - c))
                    rows.append((o["size_class"], d <= R, d))
            entry["plans"][pname] = {**summarise(rows), "query_ms_p50": float(np.percentile(times, 50))}
            print(fname, "|", pname, entry["plans"][pname], flush=True)
        results["fields"][fname] = entry

    def f(v, pct=False):
        return "—" if v is None else (f"{100 * v:.0f}%" if pct else f"{v:.2f}")

    lines = [f"# Map-quality tuning — `{a.preset}`, seed {a.seed} (tuning seed)", "",
             f"{results['queries']} queries (every object's first two phrasings × {len(sps)} starts), success radius "
             f"{R} m. Simulated sensor (MiniLM text embeddings), 2-core CPU shared with other jobs: times are "
             f"indicative only.", "",
             f"Dense explicit node map (every capture embedding, {results['dense_explicit']['bytes'] / 1e6:.1f} MB): "
             f"SR easy {f(results['dense_explicit']['easy']['sr'], True)}, hard "
             f"{f(results['dense_explicit']['hard']['sr'], True)}.", "",
             "| field | bytes at rest | val cos | planner | SR easy | SR hard | median GDist easy (m) | "
             "median GDist hard (m) | query p50 (ms) |", "|---|---|---|---|---|---|---|---|---|"]
    for fname, e in results["fields"].items():
        for pname, p in e["plans"].items():
            lines.append(f"| {fname} | {e['field_bytes'] / 1e6:.2f} MB | {e['val_mean_cos']:.3f} | {pname} | "
                         f"{f(p['easy']['sr'], True)} | {f(p['hard']['sr'], True)} | {f(p['easy']['median_gdist_m'])} | "
                         f"{f(p['hard']['median_gdist_m'])} | {p['query_ms_p50']:.1f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out + ".json").write_text(json.dumps(results, indent=1))
        Path(a.out + ".md").write_text(text)


if __name__ == "__main__":
    main()
