""""Found" that transfers: a per-site calibration from a generic vocabulary, against the fixed one.

For each site (a built bundle and the simulated capture's truth; tuning sites and sites of a layout
never fitted on), the default map's coarse-score features (``lamp_core.found_calibration.goal_features``:
best score, prominence, best atom match) are computed for the present targets (each object's first
two phrasings), the truth's absent targets, a few hundred generic object names
(``lamp_core.vocabulary``; mostly absent; what a build can score without ground truth) and held-out
capture views (random capture embeddings as goals; present by construction). Detectors:

- ``fixed``: today's logistic weights (``lamp_core.confidence``), the same on every site;
- ``vocab[...]``: features standardised by the site's own vocabulary (q50, q90 − q50), then one
  class-balanced logistic model (weights >= 0) fitted on the tuning sites' present/absent targets (the
  feature sets in brackets);

Each detector's threshold is the one a fleet would use: the score accepting 90% of the tuning sites'
present targets; the table gives, per site, the ROC AUC and the accept / reject rates at it.

    python benchmarks/found_transfer.py --tune campus0=CAP:BUNDLE --test building0-L0=CAP:BUNDLE ... --name NAME
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SETS = {"vocab[max]": (0,), "vocab[max,prom]": (0, 1), "vocab[max,prom,atom]": (0, 1, 2)}


def site_features(cap_dir: Path, bundle: Path, truth: dict, n_views: int, seed: int = 0,
                  cache: Path | None = None) -> dict:
    """Features of every goal set on one site (cached in ``cache``, an .npz, when given)."""
    from lamp_core.found_calibration import standardise, vocabulary_stats

    if cache is not None and cache.is_file():
        z = np.load(cache, allow_pickle=False)
        F = {k: z[k] for k in ("present", "absent", "vocab", "views")}
        cal = json.loads(str(z["calibration"]))
    else:
        F, cal = _compute_features(cap_dir, bundle, truth, n_views, seed)
        if cache is not None:
            np.savez(cache, **F, calibration=json.dumps(cal))
    stats = vocabulary_stats(F["vocab"])
    return {"features": F, "stats": stats, "calibration": cal,
            "std": {k: standardise(v, stats) for k, v in F.items()}, "n_present": len(F["present"]),
            "n_absent": len(F["absent"])}


def _compute_features(cap_dir: Path, bundle: Path, truth: dict, n_views: int, seed: int) -> tuple[dict, dict]:
    from lamp_core.bundle import load_bundle
    from lamp_core.capture import read_capture
    from lamp_core.encoders import get_encoder
    from lamp_core.found_calibration import goal_features
    from lamp_core.vocabulary import GENERIC_VOCABULARY

    lm = load_bundle(bundle)
    pl = lm.planner
    enc = get_encoder(lm.encoder_id)

    def emb(texts: list[str]) -> np.ndarray:
        z = np.asarray(enc.embed_text(texts), dtype=np.float32)
        return z / np.linalg.norm(z, axis=1, keepdims=True)

    present = [q for o in truth["objects"] for q in o["queries"][:2]]
    absent = [q for a in truth.get("absent_queries", []) for q in a["queries"]]
    cap = read_capture(cap_dir)
    idx = np.random.default_rng(seed).choice(len(cap.embeddings), min(n_views, len(cap.embeddings)), replace=False)
    views = cap.embeddings[idx] / np.linalg.norm(cap.embeddings[idx], axis=1, keepdims=True)
    F = {k: goal_features(pl, z) for k, z in (("present", emb(present)), ("absent", emb(absent)),
                                               ("vocab", emb(list(GENERIC_VOCABULARY))), ("views", views))}
    return F, dict(pl.found_calibration)


def logit_fixed(cal: dict, f: np.ndarray) -> np.ndarray:
    x = cal["b"] + cal["w_max"] * f[:, 0] + cal["w_prom"] * f[:, 1]
    if "w_atom" in cal:
        x = x + cal["w_atom"] * f[:, 2]
    return x


def fit_balanced(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Class-balanced logistic regression with every weight >= 0 (a higher best score, prominence or
    atom match never makes a goal less likely present: without the bound, correlated features get
    weights of opposite signs that extrapolate badly to goals unlike any of the fit)."""
    from scipy.optimize import minimize

    cw = np.where(y == 1, 0.5 / y.mean(), 0.5 / (1 - y.mean()))

    def loss(p):
        t = X @ p[1:] + p[0]
        return float(np.sum(cw * (np.logaddexp(0, t) - y * t)) / len(y) + 1e-4 * p[1:] @ p[1:])

    r = minimize(loss, np.zeros(X.shape[1] + 1), method="L-BFGS-B",
                 bounds=[(None, None)] + [(0, None)] * X.shape[1])
    return r.x[1:].astype(float), float(r.x[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tune", action="append", default=[], metavar="NAME=CAP:BUNDLE[:TRUTH]")
    ap.add_argument("--test", action="append", default=[], metavar="NAME=CAP:BUNDLE[:TRUTH]")
    ap.add_argument("--views", type=int, default=200)
    ap.add_argument("--cache", type=Path, default=None, help="directory of per-site feature files (.npz)")
    ap.add_argument("--accept", type=float, default=0.9, help="share of the tuning sites' present targets accepted")
    ap.add_argument("--name", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    from lamp_core.bench.report import auc

    sites: dict[str, dict] = {}
    role: dict[str, str] = {}
    for r, specs in (("tune", args.tune), ("test", args.test)):
        for s in specs:
            name, rest = s.split("=", 1)
            parts = rest.split(":")
            cap, bundle = Path(parts[0]), Path(parts[1])
            truth = json.loads((Path(parts[2]) if len(parts) > 2 else cap / "truth.json").read_text())
            cache = None if args.cache is None else args.cache / f"{name}.npz"
            sites[name] = site_features(cap, bundle, truth, args.views, cache=cache)
            role[name] = r
            print(name, r, {k: len(v) for k, v in sites[name]["features"].items()}, sites[name]["stats"], flush=True)
    tune = [n for n in sites if role[n] == "tune"]

    # Detectors: a logit per goal on every site.
    det: dict[str, dict[str, dict[str, np.ndarray]]] = {"fixed": {}}
    for n, s in sites.items():
        det["fixed"][n] = {k: logit_fixed(s["calibration"], s["features"][k]) for k in s["features"]}
    models: dict[str, dict] = {}
    for name, cols in SETS.items():
        if any(not np.isfinite(sites[n]["std"]["present"][:, list(cols)]).all() for n in sites):
            continue  # a site without atoms
        X = np.concatenate([np.concatenate([sites[n]["std"]["present"], sites[n]["std"]["absent"]])[:, list(cols)]
                            for n in tune])
        y = np.concatenate([np.r_[np.ones(sites[n]["n_present"]), np.zeros(sites[n]["n_absent"])] for n in tune])
        w, b = fit_balanced(X, y)
        models[name] = {"b": b, **{("w_max", "w_prom", "w_atom")[c]: float(wc) for c, wc in zip(cols, w)}}
        det[name] = {n: {k: s["std"][k][:, list(cols)] @ w + b for k in s["std"]} for n, s in sites.items()}

    doc: dict = {"sites": {n: {"role": role[n], "stats": s["stats"], "n_present": s["n_present"],
                               "n_absent": s["n_absent"]} for n, s in sites.items()},
                 "models": models, "accept_target": args.accept, "detectors": {}}
    for dname, per in det.items():
        pres = np.concatenate([per[n]["present"] for n in tune])
        thr = float(np.quantile(pres, 1 - args.accept))  # accepts >= args.accept of the tuning present
        rows = {}
        for n in sites:
            p, a, v, voc = (per[n][k] for k in ("present", "absent", "views", "vocab"))
            rows[n] = {"auc": auc(p, a), "accept_present": float((p >= thr).mean()),
                       "reject_absent": float((a < thr).mean()), "accept_views": float((v >= thr).mean()),
                       "accept_vocab": float((voc >= thr).mean()),
                       "accept_present_at_0": float((p >= 0).mean()), "reject_absent_at_0": float((a < 0).mean())}
        pooled_t = (np.concatenate([per[n]["present"] for n in tune]), np.concatenate([per[n]["absent"] for n in tune]))
        doc["detectors"][dname] = {"threshold_logit": thr, "auc_pooled_tuning": auc(*pooled_t), "sites": rows}
    args.out_dir.mkdir(parents=True, exist_ok=True)
    base = args.out_dir / f"found_transfer_{args.name}"
    base.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [f"# \"Found\" that transfers — {args.name}", "",
             f"Tuning sites (fitted on): {', '.join(tune)}; sites never fitted on: "
             f"{', '.join(n for n in sites if role[n] == 'test') or '—'}. Threshold per detector: accept "
             f"{args.accept:.0%} of the tuning sites' present targets. Command: `python benchmarks/found_transfer.py "
             f"{' '.join(argv if argv is not None else sys.argv[1:])}`", "",
             "| detector | site | role | present | absent | AUC | accept present | reject absent | accept held-out views | accept vocabulary |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for dname, d in doc["detectors"].items():
        for n, r in d["sites"].items():
            s = doc["sites"][n]
            lines.append(f"| {dname} | {n} | {s['role']} | {s['n_present']} | {s['n_absent']} | {r['auc']:.3f} | "
                         f"{r['accept_present']:.1%} | {r['reject_absent']:.1%} | {r['accept_views']:.1%} | "
                         f"{r['accept_vocab']:.1%} |")
    lines += ["", "Models (standardised features): " + json.dumps(models)]
    base.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
