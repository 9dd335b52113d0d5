"""A per-site "not on this map" calibration from what the capture provides (no ground truth).

The confidence model (:mod:`lamp_core.confidence`) is a logistic function of a query's coarse-score
features: the best score, the peak's prominence and (with site atoms) the best atom match. Fitted
once on the simulator's tuning sites, its weights do not transfer: how high a goal scores depends
on the site (how many poses, how alike its views are). Here the features are measured against the
site itself at build time: a generic vocabulary of common object names (:mod:`lamp_core.vocabulary`),
encoded with the site's text encoder, is scored against the map; most names are not on any one
site, so the spread of their features is this map's reference for "absent". A query's features are
standardised by the vocabulary's (median, and the spread between its quantiles ``Q_LO`` and ``Q_HI``)
and a site-independent logistic model (:data:`TRANSFER_MODEL`, fitted on the tuning seeds in those
standardised units by ``benchmarks/found_transfer.py``) gives the confidence. Folded back into the
raw features it is the same logistic form as before, so the bundle stores only its weights
(``bundle.json`` ``found_calibration``) and :func:`lamp_core.confidence.confidence` answers unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .confidence import found_features

FEATURES = ("w_max", "w_prom", "w_atom")
"""The confidence model's weights, one per feature (best score, prominence, best atom match)."""
Q_LO, Q_HI = 0.5, 0.9
"""Vocabulary quantiles a feature is standardised by: ``(x − q50) / (q90 − q50)``."""

TRANSFER_MODEL: dict[str, float] = {"b": 0.212, "w_max": 0.0, "w_prom": 0.350, "w_atom": 1.245}
"""Logistic weights on the standardised features of a map with site atoms (bias ``b``): a class-balanced
fit with weights >= 0 on the tuning sites campus 0 and small 0 (benchmarks/found_transfer.py,
"vocab[max,prom,atom]"; the best score's weight went to its bound: beside the atom match it adds
nothing there), the bias moved so that confidence ½ accepts 90% of their present targets (the
threshold a fleet would use)."""
TRANSFER_MODEL_NO_ATOMS: dict[str, float] = {"b": 0.196, "w_max": 0.565, "w_prom": 0.638}
"""The same for a map without site atoms ("vocab[max,prom]")."""


def goal_features(planner: Any, Z: np.ndarray, batch: int = 256) -> np.ndarray:
    """``[B, 3]`` features of unit goals ``Z [B, d]`` on ``planner``'s map: best coarse score,
    prominence (:func:`lamp_core.confidence.found_features`) and best atom match (NaN without atoms)."""
    Z = np.asarray(Z, dtype=np.float32)
    out = np.full((len(Z), 3), np.nan)
    for i in range(0, len(Z), batch):
        zb = Z[i:i + batch]
        hs, ss = planner._coarse_scores(np.ascontiguousarray(zb.T))  # [K, H, b], [S, H, b]
        for j in range(len(zb)):
            out[i + j, :2] = found_features(hs[..., j], ss[..., j])
    if planner.atoms is not None:
        out[:, 2] = np.abs(Z @ planner.atoms.T).max(1)
    return out


def vocabulary_stats(features: np.ndarray) -> dict[str, list[float]]:
    """Per feature, the vocabulary's ``[q50, q90 − q50]`` (the standardisation; NaN features skipped)."""
    stats = {}
    for k, name in enumerate(FEATURES):
        x = features[:, k]
        x = x[np.isfinite(x)]
        if len(x):
            lo, hi = np.quantile(x, [Q_LO, Q_HI])
            stats[name] = [float(lo), float(max(hi - lo, 1e-6))]
    return stats


def standardise(features: np.ndarray, stats: dict[str, list[float]]) -> np.ndarray:
    """``features [B, 3]`` in the vocabulary's units (NaN where the site has no such feature)."""
    out = np.full(features.shape, np.nan)
    for k, name in enumerate(FEATURES):
        if name in stats:
            c, s = stats[name]
            out[:, k] = (features[:, k] - c) / s
    return out


def site_calibration(stats: dict[str, list[float]], model: dict[str, float] | None = None) -> dict[str, float]:
    """The raw-feature logistic weights (``b``, ``w_max``, ``w_prom``[, ``w_atom``]) equal to ``model``
    on the features standardised by ``stats``: ``w·(x − c)/s = (w/s)·x − w·c/s``."""
    model = TRANSFER_MODEL if model is None else model
    out = {"b": float(model.get("b", 0.0))}
    for name in FEATURES:
        w = float(model.get(name, 0.0))
        if name not in model or name not in stats:
            continue
        c, s = stats[name]
        out[name] = w / s
        out["b"] -= w * c / s
    return out


def calibrate_map(planner: Any, encoder: Any, vocabulary: tuple[str, ...] | None = None,
                  model: dict[str, float] | None = None) -> dict[str, Any]:
    """``{"calibration": weights, "stats": vocabulary stats, "vocabulary_size": n}`` of one level's
    map: the vocabulary encoded with the map's ``encoder``, scored, standardised (build time)."""
    from .vocabulary import GENERIC_VOCABULARY

    vocab = GENERIC_VOCABULARY if vocabulary is None else vocabulary
    Z = np.asarray(encoder.embed_text(list(vocab)), dtype=np.float32)
    Z /= np.maximum(np.linalg.norm(Z, axis=1, keepdims=True), 1e-12)
    stats = vocabulary_stats(goal_features(planner, Z))
    if model is None:
        model = TRANSFER_MODEL if planner.atoms is not None else TRANSFER_MODEL_NO_ATOMS
    m = dict(model)
    if planner.atoms is None:
        stats.pop("w_atom", None)
        m.pop("w_atom", None)
    return {"calibration": site_calibration(stats, m), "stats": stats, "vocabulary_size": len(vocab)}
