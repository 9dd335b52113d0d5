"""The baselines' "not on this map" detector, so that the ``found`` numbers compare like with like.

The implicit map says "not on this map" when its calibrated confidence (a class-balanced
logistic regression of present against absent targets on its coarse-score features, fitted on
the tuning seeds) is below ½. The node and grid baselines have no detector of their own; here
they get the same kind of detector on the one feature they have, their best score: a
class-balanced logistic regression of present against absent on the best score, fitted on the
tuning seeds' results (``lamp bench paper --seeds 0,4 --groups main``), and ``found`` is the best
score at or above the score where that regression gives ½.

    lamp bench calibrate-found TUNING/results.json [--into lamp_core/bench/found_thresholds.json]

writes one entry per preset (the rows' thresholds, their accept / reject rates on the tuning
seeds, the seeds and the commit they were fitted at); :func:`load_thresholds` reads it back for
the report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..fsio import atomic_write_text

THRESHOLDS_FILE = Path(__file__).with_name("found_thresholds.json")
"""The committed calibrations, one per bench preset."""
FORMAT = "lamp-bench-found/1"


def balanced_threshold(present: np.ndarray, absent: np.ndarray) -> float:
    """The score where a class-balanced logistic regression of present (1) against absent (0)
    on the score gives ½ (unregularised; the classes weigh equally whatever their counts)."""
    from sklearn.linear_model import LogisticRegression

    present, absent = np.asarray(present, float), np.asarray(absent, float)
    if len(present) == 0 or len(absent) == 0:
        raise ConfigError("a 'found' threshold needs present and absent targets", pointer="absent")
    x = np.concatenate([present, absent])[:, None]
    y = np.concatenate([np.ones(len(present)), np.zeros(len(absent))])
    if np.ptp(x) == 0:
        return float(x[0, 0])
    mu, sd = float(x.mean()), float(x.std())  # standardised: the solver converges alike on any score scale
    lr = LogisticRegression(C=np.inf, class_weight="balanced", max_iter=1000).fit((x - mu) / sd, y)
    w, b = float(lr.coef_[0, 0]), float(lr.intercept_[0])
    if w <= 0:  # no separation in the right direction: accept everything at or above the lowest score
        return float(x.min())
    return mu - sd * b / w


def calibrate(doc: dict[str, Any], commit: str | None = None) -> dict[str, Any]:
    """Thresholds of every node and grid row of a ``run_bench`` results document (pooled over
    its seeds, which should be the tuning seeds) with their rates there."""
    from .report import auc

    rows: dict[str, Any] = {}
    for v in doc["variants"]:
        if v["kind"] not in ("node", "grid") or v["name"] in rows:
            continue
        per = doc["results"].get(v["key"], {}).get("per_seed", {})
        ps = np.array([r["score"] for p in per.values() for r in p["rows"]], float)
        ns = np.array([a["score"] for p in per.values() for a in p.get("absent", [])], float)
        if not len(ps) or not len(ns):
            continue
        t = balanced_threshold(ps, ns)
        rows[v["name"]] = {"threshold": round(t, 6), "accept_present": float(np.mean(ps >= t)),
                           "reject_absent": float(np.mean(ns < t)), "auc": auc(ps, ns),
                           "n_present": int(len(ps)), "n_absent": int(len(ns))}
    return {"preset": doc["preset"], "seeds": [int(s) for s in doc["seeds"]], "commit": commit,
            "vocabulary": (doc.get("bench_preset") or {}).get("vocabulary", "tuning"),
            "method": "class-balanced logistic regression of present against absent on the best score; "
                      "threshold where it gives 1/2", "rows": rows}


def write_thresholds(entry: dict[str, Any], path: str | Path = THRESHOLDS_FILE) -> Path:
    """Merge ``entry`` (:func:`calibrate`) into the thresholds file under its preset."""
    path = Path(path)
    doc = json.loads(path.read_text()) if path.is_file() else {"format": FORMAT, "presets": {}}
    doc["presets"][entry["preset"]] = entry
    atomic_write_text(path, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return path


def load_thresholds(preset: str, path: str | Path = THRESHOLDS_FILE) -> dict[str, Any] | None:
    """The calibration of ``preset`` (``{rows: {name: {threshold, ...}}, seeds, ...}``) with its
    ``source`` (the file), or None when there is none."""
    path = Path(path)
    if not path.is_file():
        return None
    entry = json.loads(path.read_text()).get("presets", {}).get(preset)
    if entry is None:
        return None
    return {**entry, "source": path.name}
