"""Fit the "not on this map" calibration (``lamp_core.planner.FOUND_CALIBRATION``) on tuning seeds.

For each (capture, bundle) pair: the coarse-score features of ``Planner.confidence`` for every
present object's query phrasings and for the absent-target queries (the truth file's
``absent_queries``; else the query phrasings of the simulator's catalogue categories not placed in
the site). A class-balanced logistic regression on (best score, prominence) gives the weights;
the report states the accept / reject rates at the default threshold and the ROC AUC. With
``--atoms`` the best site-atom match (``lamp_core.atoms``) is a third feature (``FOUND_CALIBRATION_ATOMS``):
the bundle's atoms, or, for a bundle built without them, atoms fitted from the capture by the
build's own ``fit_atoms`` with its defaults; each site is also held out once (fit on the others).

    python benchmarks/calibrate_found.py --pair CAPTURE BUNDLE [--pair ...] --out benchmarks/results/found_calibration
    python benchmarks/calibrate_found.py --atoms --pair ... --out benchmarks/results/found_calibration_atoms
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

from lamp_core.atoms import atom_match
from lamp_core.bench.report import auc


def absent_queries(truth: dict) -> list[str]:
    if truth.get("absent_queries"):
        return [q for a in truth["absent_queries"] for q in (a.get("queries") or [a["query"]])]
    from lamp_core.sim import CATALOGUE

    placed = {o["name"] for o in truth["objects"]}
    return [q for c in CATALOGUE if c.name not in placed for q in c.queries]


def features(planner, z: np.ndarray, atoms: np.ndarray | None = None) -> tuple[float, ...]:
    """The inputs of ``Planner.confidence`` for goal ``z`` (with ``atoms``: the best atom match too)."""
    f = planner.found_features(*planner._coarse_scores(z))
    return f if atoms is None else (*f, atom_match(atoms, z))


def roc(pos: np.ndarray, neg: np.ndarray) -> list[tuple[float, float, float]]:
    """``(threshold, accept rate of present, reject rate of absent)`` at every distinct score."""
    ts = np.unique(np.concatenate([pos, neg, [0.0, 1.0]]))
    return [(float(t), float((pos >= t).mean()), float((neg < t).mean())) for t in ts]


NAMES = ("w_max", "w_prom", "w_atom")


def fit(X: np.ndarray, y: np.ndarray) -> dict[str, float]:
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Xs = (X - mu) / sd
    w_cls = np.where(y == 1, 0.5 / y.mean(), 0.5 / (1 - y.mean()))

    def loss(w):
        t = Xs @ w[1:] + w[0]
        return float((w_cls * (np.logaddexp(0, t) - y * t)).sum() + 1e-3 * (w[1:] ** 2).sum())

    w = minimize(loss, np.zeros(X.shape[1] + 1), method="BFGS").x
    # back to raw features: logit = b + w_max * max + w_prom * prom (+ w_atom * atom)
    raw = w[1:] / sd
    return {"b": float(w[0] - raw @ mu), **{n: float(v) for n, v in zip(NAMES, raw)}}


def predict(w: dict[str, float], X: np.ndarray) -> np.ndarray:
    """Confidence (0–1) of feature rows ``X`` under weights ``w``."""
    return 1 / (1 + np.exp(-(w["b"] + X @ np.array([w[n] for n in NAMES[: X.shape[1]]]))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pair", nargs=2, action="append", metavar=("CAPTURE", "BUNDLE"), required=True)
    ap.add_argument("--atoms", action="store_true", help="the best site-atom match as a third feature")
    ap.add_argument("--out", default="benchmarks/results/found_calibration")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from lamp_core.atoms import fit_atoms
    from lamp_core.bundle import load_bundle
    from lamp_core.capture import read_capture
    from lamp_core.encoders import get_encoder

    X, y, site_of, per_site = [], [], [], []
    for cap, bdir in a.pair:
        truth = json.loads((Path(cap) / "truth.json").read_text())
        m = load_bundle(bdir)
        enc = get_encoder(m.encoder_id)
        atoms = None
        if a.atoms:
            atoms = m.atoms if m.atoms is not None else fit_atoms(read_capture(Path(cap), require_embeddings=True).embeddings)
        pres = [q for o in truth["objects"] for q in o["queries"]]
        absn = absent_queries(truth)
        for qs, lab in ((pres, 1), (absn, 0)):
            for z in enc.embed_text(qs):
                X.append(features(m.planner, z, atoms))
                y.append(lab)
                site_of.append(len(per_site))
        per_site.append({"capture": cap, "site": m.site, "seed": truth.get("seed"), "present": len(pres),
                         "absent": len(absn)})
    X, y, site_of = np.asarray(X), np.asarray(y, dtype=float), np.asarray(site_of)
    w = fit(X, y)
    p = predict(w, X)
    pos, neg = p[y == 1], p[y == 0]
    single = {n: auc(X[y == 1, i], X[y == 0, i]) for i, n in enumerate(("max", "prominence", "atom")[: X.shape[1]])}
    held = []
    for i, info in enumerate(per_site):  # each site held out once: fit on the others, score it
        tr, te = site_of != i, site_of == i
        if len(per_site) > 1:
            q = predict(fit(X[tr], y[tr]), X[te])
            held.append({"site": info["site"], "seed": info["seed"], "auc": auc(q[y[te] == 1], q[y[te] == 0]),
                         "accept_present": float((q[y[te] == 1] >= 0.5).mean()),
                         "reject_absent": float((q[y[te] == 0] < 0.5).mean())})
    out = {"weights": w, "sites": per_site, "auc": auc(pos, neg), "auc_single": single, "held_out_sites": held,
           "at_0.5": {"accept_present": float((pos >= 0.5).mean()), "reject_absent": float((neg < 0.5).mean())},
           "roc": roc(pos, neg)}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out + ".json").write_text(json.dumps(out, indent=1))
    feats = "best coarse score, prominence of the peak" + (", best site-atom match" if a.atoms else "")
    lines = ["# \"Not on this map\" calibration (tuning seeds)", "",
             f"Class-balanced logistic regression on ({feats}) over present-object and absent-target queries of: "
             + ", ".join(f"{s['site']} seed {s['seed']}" for s in per_site),
             "", "- weights: " + ", ".join(f"{k} = {v:.3f}" for k, v in w.items()),
             f"- ROC AUC: {out['auc']:.3f} (" + ", ".join(f"{k} alone {v:.3f}" for k, v in single.items()) + ")",
             f"- at threshold 0.5: accepts {100 * out['at_0.5']['accept_present']:.1f}% of present queries, rejects "
             f"{100 * out['at_0.5']['reject_absent']:.1f}% of absent ones"]
    for h in held:
        lines.append(f"- {h['site']} seed {h['seed']} held out (fit on the others): AUC {h['auc']:.3f}, accepts "
                     f"{100 * h['accept_present']:.1f}%, rejects {100 * h['reject_absent']:.1f}%")
    Path(a.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
