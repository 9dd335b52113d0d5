"""Fit the "not on this map" calibration (``lamp_core.planner.FOUND_CALIBRATION``) on tuning seeds.

For each (capture, bundle) pair: the coarse-score features of ``Planner.confidence`` for every
present object's query phrasings and for the absent-target queries (the truth file's
``absent_queries``; else the query phrasings of the simulator's catalogue categories not placed in
the site). A class-balanced logistic regression on (best score, prominence) gives the weights;
the report states the accept / reject rates at the default threshold and the ROC AUC.

    python benchmarks/calibrate_found.py --pair CAPTURE BUNDLE [--pair ...] --out benchmarks/results/found_calibration
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

from lamp_core.bench.report import auc


def absent_queries(truth: dict) -> list[str]:
    if truth.get("absent_queries"):
        return [q for a in truth["absent_queries"] for q in (a.get("queries") or [a["query"]])]
    from lamp_core.sim import CATALOGUE

    placed = {o["name"] for o in truth["objects"]}
    return [q for c in CATALOGUE if c.name not in placed for q in c.queries]


def features(planner, z: np.ndarray) -> tuple[float, float]:
    """The two inputs of ``Planner.confidence`` for goal ``z``."""
    return planner.found_features(planner.heading_mu @ z, planner.sup_mu @ z)


def roc(pos: np.ndarray, neg: np.ndarray) -> list[tuple[float, float, float]]:
    """``(threshold, accept rate of present, reject rate of absent)`` at every distinct score."""
    ts = np.unique(np.concatenate([pos, neg, [0.0, 1.0]]))
    return [(float(t), float((pos >= t).mean()), float((neg < t).mean())) for t in ts]


def fit(X: np.ndarray, y: np.ndarray) -> dict[str, float]:
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Xs = (X - mu) / sd
    w_cls = np.where(y == 1, 0.5 / y.mean(), 0.5 / (1 - y.mean()))

    def loss(w):
        t = Xs @ w[1:] + w[0]
        return float((w_cls * (np.logaddexp(0, t) - y * t)).sum() + 1e-3 * (w[1:] ** 2).sum())

    w = minimize(loss, np.zeros(3), method="BFGS").x
    # back to raw features: logit = b + w_max * max + w_prom * prom
    wm, wp = w[1] / sd[0], w[2] / sd[1]
    return {"b": float(w[0] - wm * mu[0] - wp * mu[1]), "w_max": float(wm), "w_prom": float(wp)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pair", nargs=2, action="append", metavar=("CAPTURE", "BUNDLE"), required=True)
    ap.add_argument("--out", default="benchmarks/results/found_calibration")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from lamp_core.bundle import load_bundle
    from lamp_core.encoders import get_encoder

    X, y, per_site = [], [], []
    for cap, bdir in a.pair:
        truth = json.loads((Path(cap) / "truth.json").read_text())
        m = load_bundle(bdir)
        enc = get_encoder(m.encoder_id)
        pres = [q for o in truth["objects"] for q in o["queries"]]
        absn = absent_queries(truth)
        for qs, lab in ((pres, 1), (absn, 0)):
            for z in enc.embed_text(qs):
                X.append(features(m.planner, z))
                y.append(lab)
        per_site.append({"capture": cap, "site": m.site, "seed": truth.get("seed"), "present": len(pres),
                         "absent": len(absn)})
    X, y = np.asarray(X), np.asarray(y, dtype=float)
    w = fit(X, y)
    p = 1 / (1 + np.exp(-(w["b"] + X @ np.array([w["w_max"], w["w_prom"]]))))
    pos, neg = p[y == 1], p[y == 0]
    out = {"weights": w, "sites": per_site, "auc": auc(pos, neg),
           "auc_max_only": auc(X[y == 1, 0], X[y == 0, 0]), "auc_prominence_only": auc(X[y == 1, 1], X[y == 0, 1]),
           "at_0.5": {"accept_present": float((pos >= 0.5).mean()), "reject_absent": float((neg < 0.5).mean())},
           "roc": roc(pos, neg)}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out + ".json").write_text(json.dumps(out, indent=1))
    lines = ["# \"Not on this map\" calibration (tuning seed)", "",
             "Class-balanced logistic regression on (best coarse score, prominence of the peak) over "
             "present-object and absent-target queries of: " + ", ".join(f"{s['site']} seed {s['seed']}" for s in per_site),
             "", f"- weights: b = {w['b']:.3f}, w_max = {w['w_max']:.3f}, w_prom = {w['w_prom']:.3f}",
             f"- ROC AUC: {out['auc']:.3f} (best score alone {out['auc_max_only']:.3f}, prominence alone "
             f"{out['auc_prominence_only']:.3f})",
             f"- at threshold 0.5: accepts {100 * out['at_0.5']['accept_present']:.1f}% of present queries, rejects "
             f"{100 * out['at_0.5']['reject_absent']:.1f}% of absent ones"]
    Path(a.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
