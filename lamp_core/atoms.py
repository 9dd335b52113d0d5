"""Site atoms: a small dictionary of what the capture's cameras saw, for "not on this map".

A camera's embedding mixes everything in view (the ground, facades, every object) into one vector;
the best cosine of a goal to the map is then high for an absent target whenever something alike
is in view. At build time the capture's embeddings, centred on their mean (which carries the
background every view shares), are sparse-coded (scikit-learn's ``MiniBatchDictionaryLearning``):
each atom is one recurring component of the views — mostly one object or surface. How well the goal
matches its best atom (``max |atom · z|``) says whether the site holds something like the goal,
with less of the mixture in the way; :meth:`lamp_core.planner.Planner.confidence` uses it beside
the coarse scores. Stored as ``atoms.safetensors`` (fp16, ``[A, d]`` unit rows): what a robot run
provides (derived from its embeddings), no ground truth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .encoders import normalize_rows

ATOMS_FILE = "atoms.safetensors"
SITE_ATOMS = 128
"""Default atom count. Pooled over the tuning seeds (campus seeds 0 and 4, small seed 0;
benchmarks/results/found_calibration_atoms.md) the best atom alone separates present from absent
targets with AUC 0.751, the best coarse score with 0.643. 64 against 128 atoms was compared in an
exploration on campus / small seed 0 that is not a committed script: 0.71 / 0.76 against 0.73 / 0.81."""


def fit_atoms(embeddings: np.ndarray, count: int = SITE_ATOMS, *, sample: int = 8000, alpha: float = 0.1,
              iterations: int = 20, seed: int = 0, init: np.ndarray | None = None) -> np.ndarray:
    """``count`` unit atoms ``[A, d]`` (float32) of the centred, normalised ``embeddings [N, d]``:
    a sparse dictionary (L1 weight ``alpha``) fitted on at most ``sample`` of them (drawn with
    ``seed``), ``iterations`` passes, starting from ``init [count, d]`` when given (a map update
    refits its atoms from the old ones). Deterministic for a given input and seed."""
    from sklearn.decomposition import MiniBatchDictionaryLearning

    x = np.asarray(embeddings, dtype=np.float32)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"site atoms need embeddings [N, d], got {x.shape}")
    count = int(min(count, len(x)))
    unit = normalize_rows(x)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(unit), min(sample, len(unit)), replace=False))
    sub = normalize_rows(unit[pick] - unit.mean(0))  # centred on the mean of every view, then sampled
    kw = {} if init is None or len(init) != count else {"dict_init": np.asarray(init, dtype=np.float32)}
    dl = MiniBatchDictionaryLearning(n_components=count, alpha=alpha, batch_size=256, max_iter=iterations,
                                     random_state=seed, **kw)
    return normalize_rows(dl.fit(sub).components_.astype(np.float32))


def atom_match(atoms: np.ndarray, z: np.ndarray) -> float:
    """How well unit goal ``z [d]`` matches its best atom: ``max |atoms · z|`` (an atom's sign is arbitrary)."""
    return float(np.abs(atoms @ z).max())


def save_atoms(path: Path, atoms: np.ndarray) -> None:
    """Unit atoms (fp16) as ``safetensors``."""
    from safetensors.numpy import save_file

    save_file({"atoms": np.ascontiguousarray(normalize_rows(atoms).astype(np.float16))}, str(path))


def load_atoms(path: Path, dim: int) -> np.ndarray:
    """``[A, d]`` float32 unit rows; BundleError if malformed."""
    from safetensors.numpy import load_file

    from .errors import BundleError

    try:
        a = np.asarray(load_file(str(path))["atoms"], dtype=np.float32)
    except Exception as e:  # noqa: BLE001 - a bad file is a bad bundle
        raise BundleError(f"{path}: cannot read the site atoms: {e}") from None
    if a.ndim != 2 or a.shape[1] != dim or len(a) == 0 or not np.all(np.isfinite(a)):
        raise BundleError(f"{path}: site atoms must be [A, {dim}] finite numbers, got {a.shape}")
    return normalize_rows(a)
