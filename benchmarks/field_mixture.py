"""The vMF mixture head on a tuning seed: field-only success (keyframes off) for C = 1, 2, 3 components.

One simulated site (a tuning seed; held-out seeds are for ``lamp bench paper``), the bench's own
machinery (``lamp_core.bench.run.SeedRun``: the bench preset's build, queries, starts and scoring,
so a row here is the row ``lamp bench paper`` would give on this seed): for each component count C
the campus build with ``field_overrides.components = C`` is built once (or taken from ``--bundle``),
then asked every present query (each object's first two phrasings x the preset's starts) and every
absent one, as

- field only: ``PlannerConfig(keyframes=False)``, the keyframe memory neither loaded nor charged
  (the bench's "without the keyframe memory" row); for C > 1 at each ``--min-weights`` (components
  below that weight do not score, ``lamp_core.mixture.scoring_directions``);
- field only, ``--headings`` evenly spaced coarse headings (finer than the rig's 4);
- the default map (field + keyframe memory);

beside the dense node map (every capture pose's embedding). Success easy / hard = large / small
objects within the truth's radius, as in the reports.

    python benchmarks/field_mixture.py --capture CAP --work /tmp/fm --components 1,2,3 --name campus_seed0

Writes ``benchmarks/results/field_mixture_<name>.json`` and ``.md``.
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


def _sr(rows: list[dict], cls: str | None) -> float:
    r = [x["success"] for x in rows if cls is None or x["size_class"] == cls]
    return float(np.mean(r)) if r else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path, required=True, help="simulated capture (with truth.json)")
    ap.add_argument("--preset", default="campus", help="bench preset (its build and query counts)")
    ap.add_argument("--seed", type=int, default=0, help="recorded only: the seed the capture was simulated with")
    ap.add_argument("--work", type=Path, required=True, help="where the builds go")
    ap.add_argument("--components", default="1,2,3")
    ap.add_argument("--bundle", action="append", default=[], metavar="C=DIR",
                    help="an already built bundle of the preset's build with C components")
    ap.add_argument("--min-weights", default="0,0.05,0.15",
                    help="scoring min weights of the field-only row (C > 1); the first for the other rows")
    ap.add_argument("--headings", type=int, default=8)
    ap.add_argument("--build-extra", default="{}", help="JSON of further build overrides for every build")
    ap.add_argument("--no-dense", action="store_true", help="skip the dense node map row")
    ap.add_argument("--minor-penalties", default="",
                    help="field-only and default rows (C > 1) scoring a pose by max(dominant cos, best minor cos - penalty) "
                         "for each of these penalties (comma-separated; the planner's coarse scores patched here)")
    ap.add_argument("--rows", default="field,headings,default", help="which of field,headings,default,fine to ask")
    ap.add_argument("--name", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from lamp_core.baselines import ram_nbytes
    from lamp_core.bench import run as bench_run
    from lamp_core.bench.config import BENCH_PRESETS, Variant
    from lamp_core.bench.report import _absent_stats
    from lamp_core.bundle import load_bundle
    from lamp_core.bench.config import canonical

    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    cap = work / "capture"
    if not cap.exists():
        cap.symlink_to(args.capture.resolve())
    bench_run.cached_site = lambda *a, **k: cap  # the given capture, not a fresh simulation
    preset = BENCH_PRESETS[args.preset]
    t0 = time.perf_counter()
    sr = bench_run.SeedRun(preset, args.seed, work, progress=False)
    given = {int(k): Path(v) for k, v in (b.split("=", 1) for b in args.bundle)}
    extra = json.loads(args.build_extra)
    comps = [int(c) for c in args.components.split(",")]
    mws = [float(w) for w in args.min_weights.split(",")]
    doc: dict = {"preset": args.preset, "seed": args.seed, "capture": str(args.capture), "build_extra": extra,
                 "present_queries": len(sr.present) * len(sr.start_poses), "absent_queries": len(sr.z_absent),
                 "success_radius_m": float(sr.truth["success_radius_m"]), "rows": []}

    def record(name: str, c: int | None, method, info: dict, **kw) -> None:
        t = time.perf_counter()
        rows, absent, _ = sr.ask(method)
        ab = _absent_stats(rows, absent)
        row = {"row": name, "components": c, **kw, "sr_easy": _sr(rows, "large"), "sr_hard": _sr(rows, "small"),
               "sr_all": _sr(rows, None), "bytes_at_rest": info.get("bytes_at_rest"),
               "auc_score": ab["auc"], "auc_confidence": ab["auc_confidence"],
               "found_present": ab["found_present"], "rejected_absent": ab["rejected_absent"],
               "ask_s": time.perf_counter() - t}
        doc["rows"].append(row)
        print(json.dumps(row), flush=True)

    dense = Variant("Node dense (every capture pose)", "main", "node", baseline={"nodes": "dense"})
    for c in comps:
        build = {**extra, **({"field_overrides": {**extra.get("field_overrides", {}), "components": c}}
                            if c > 1 else {})}
        if c in given:
            sr._maps[canonical(build)] = load_bundle(given[c])
            sr.builds[canonical(build)] = {"build": build, "bundle": str(given[c]), "build_s": None, "cached": True}
        t = time.perf_counter()
        m = sr.lamp_map(build)
        built = sr.builds[canonical(build)]
        tr = m.meta.get("training") or {}
        print(f"C={c}: bundle {built['bundle']} ({'given' if c in given else f'{time.perf_counter() - t:.0f} s'})",
              flush=True)
        field_info = {"build_s": built.get("build_s"), "bundle": built["bundle"],
                      "val_mean_cos": tr.get("val_mean_cos"), "val_nll": tr.get("val_nll")}
        if c == comps[0] and not args.no_dense:
            nm, info = sr.prepare(dense, {}, {}, {})
            record(dense.name, None, nm, info)
        variants = [("field only", {"keyframes": False}, ("keyframes",)),
                    (f"field only, {args.headings} coarse headings", {"keyframes": False,
                                                                     "coarse_headings": args.headings}, ("keyframes",)),
                    ("default map (field + keyframes)", {}, ()),
                    ("field only, paper's fine stage (sampled + 15 Adam steps, λ 5/m)",
                     {"keyframes": False, "fine": True, "refine_steps": 15, "lambda_dist": 5.0}, ("keyframes",))]
        keep = dict(zip(("field", "headings", "default", "fine"), variants))
        variants = [keep[r] for r in args.rows.split(",")]
        for name, planner, wo in variants:
            v = Variant(name, "coarse", "implicit", planner=planner, without=wo)
            lm, info = sr.prepare(v, build, {}, planner)
            pl = lm.planner
            cache_b = int(ram_nbytes(pl))  # everything the planner holds to answer (caches, field, graph)
            for mw in (mws if c > 1 and name == "field only" else [mws[0]] if c > 1 else [None]):
                if mw is not None:
                    pl.set_mixture(mw)
                record(name, c, lm, info, min_weight=mw, coarse_cache_bytes=cache_b, **field_info)
            if c > 1 and args.minor_penalties and "headings" not in name:
                mix = []
                for poses in (pl.heading_poses, pl.sup_poses):
                    mu, _, w = pl.field.predict_mixture(poses.reshape(-1, 7))
                    dom = w == w.max(1, keepdims=True)
                    mix.append((mu.reshape(*poses.shape[:2], *mu.shape[1:]), dom.reshape(*poses.shape[:2], -1)))
                for pen in (float(x) for x in args.minor_penalties.split(",")):
                    def scores(Z, pen=pen):
                        out = []
                        for mu, dom in mix:
                            sc = (mu.reshape(-1, mu.shape[-1]) @ Z).reshape(*mu.shape[:-1], *Z.shape[1:])
                            off = np.where(dom, 0.0, -pen).astype(np.float32)
                            out.append((sc + (off[..., None] if Z.ndim == 2 else off)).max(axis=2))
                        return out[0], out[1]
                    pl._coarse_scores = scores
                    record(f"{name}, minor component penalty {pen:g}", c, lm, info, min_weight=0.0,
                           coarse_cache_bytes=cache_b, minor_penalty=pen, **field_info)
                del pl._coarse_scores
    doc["seconds"] = time.perf_counter() - t0
    args.out_dir.mkdir(parents=True, exist_ok=True)
    base = args.out_dir / f"field_mixture_{args.name}"
    base.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [f"# vMF mixture head — `{args.preset}` seed {args.seed} (tuning seed)", "",
             f"{doc['present_queries']} present queries, {doc['absent_queries']} absent; success within "
             f"{doc['success_radius_m']:g} m. Command: `python benchmarks/field_mixture.py "
             f"{' '.join(argv if argv is not None else sys.argv[1:])}`. Build extras: `{json.dumps(extra)}`.", "",
             "| row | C | min weight | bytes at rest | planner RAM | val cos | SR easy | SR hard | "
             "AUC (score) | found present | rejected absent |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def f(x, fmt):
        return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else fmt.format(x)

    for r in doc["rows"]:
        lines.append(f"| {r['row']} | {f(r['components'], '{}')} | {f(r.get('min_weight'), '{:g}')} | "
                     f"{f(r['bytes_at_rest'] and r['bytes_at_rest'] / 1e6, '{:.2f} MB')} | "
                     f"{f(r.get('coarse_cache_bytes') and r['coarse_cache_bytes'] / 1e6, '{:.1f} MB')} | "
                     f"{f(r.get('val_mean_cos'), '{:.3f}')} | {r['sr_easy']:.1%} | {r['sr_hard']:.1%} | "
                     f"{f(r['auc_score'], '{:.3f}')} | {f(r['found_present'], '{:.1%}')} | "
                     f"{f(r['rejected_absent'], '{:.1%}')} |")
    base.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {base}.json/.md ({doc['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
