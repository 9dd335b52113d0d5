"""How sure a query is that its goal is on this map ("not on this map"): a logistic model of the
coarse stage's best score, the peak's prominence and (with site atoms) the goal's best atom match.

The weights were fitted on the simulator's tuning seeds by ``benchmarks/calibrate_found.py``.
"""

from __future__ import annotations

import math

import numpy as np

from .atoms import atom_match

FOUND_CALIBRATION: dict[str, float] = {"b": -2.328, "w_max": 3.164, "w_prom": 0.626}
"""Logistic weights of ``Planner.confidence`` for a bundle without site atoms (bias ``b``, best score
``w_max``, prominence ``w_prom``); fitted by benchmarks/calibrate_found.py on seed 0 (the tuning seed)
of the simulated sites."""
FOUND_CALIBRATION_ATOMS: dict[str, float] = {"b": -2.935, "w_max": -1.681, "w_prom": 0.150, "w_atom": 10.099}
"""The same with the best site-atom match (``w_atom``, ``lamp_core.atoms``), for bundles with site atoms;
fitted with ``--atoms`` on the tuning seeds campus 0 and 4 and small 0. Each of those sites held out in
turn (fit on the other two): AUC 0.711 / 0.771 / 0.811 against 0.648 / 0.708 / 0.671 without the atom
feature (benchmarks/results/found_calibration_atoms.md)."""


def calibration_for(found_calibration: dict[str, float] | None, atoms: np.ndarray | None) -> dict[str, float]:
    """The weights a map uses: the bundle's own, else :data:`FOUND_CALIBRATION_ATOMS` with atoms and
    :data:`FOUND_CALIBRATION` without (a calibration that needs atoms falls back without them)."""
    if atoms is not None:
        cal = found_calibration or FOUND_CALIBRATION_ATOMS
    else:
        cal = found_calibration if found_calibration and "w_atom" not in found_calibration else FOUND_CALIBRATION
    return dict(cal)


def found_features(hs: np.ndarray, ss: np.ndarray) -> tuple[float, float]:
    """The inputs of :func:`confidence` from one query's coarse scores ``hs`` (nodes × headings)
    and ``ss`` (edge support points × headings): the best score and the peak's prominence
    ``(max − q99) / std`` over all of them."""
    s = np.concatenate([hs.ravel(), ss.ravel()])
    mx = float(s.max())
    k = int(0.99 * (len(s) - 1))
    return mx, (mx - float(np.partition(s, k)[k])) / max(float(s.std()), 1e-6)


def confidence(calibration: dict[str, float], atoms: np.ndarray | None, hs: np.ndarray, ss: np.ndarray,
               z: np.ndarray) -> float:
    """Probability (0–1) that the goal ``z`` is on this map, from the coarse scores of one query
    and, when the bundle has site atoms, how well ``z`` matches its best atom.

    A present target stands out of the rest of the map; an absent one's best pose is one of many
    alike, and matches no recurring component of the site's views well. A logistic model of
    :func:`found_features` (and :func:`lamp_core.atoms.atom_match`) with the weights
    ``calibration`` (:func:`calibration_for`) gives the probability.
    """
    mx, prom = found_features(hs, ss)
    w = calibration
    logit = w["b"] + w["w_max"] * mx + w["w_prom"] * prom
    if "w_atom" in w:  # only with atoms (see calibration_for)
        logit += w["w_atom"] * atom_match(atoms, z)
    return float(1.0 / (1.0 + math.exp(-max(min(logit, 50.0), -50.0))))
