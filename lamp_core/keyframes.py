"""Keyframe memory: the capture poses whose embeddings the field explains worst, kept as they are.

A neural field smooths: what few poses saw (a small object glimpsed from two or three places)
is averaged away with what their neighbours saw. At build time the field is evaluated at every
capture pose; the ``count`` poses of lowest cosine between the field's mean direction and the
pose's own embedding are the ones it fits worst, and their pose and embedding (fp16) go into
the bundle as ``keyframes.safetensors``. The coarse stage scores them beside the field
(:class:`lamp_core.planner.Planner`): a keyframe whose embedding matches the goal better than
the field's best pose by ``PlannerConfig.keyframe_margin`` becomes the goal. What is stored is
what a robot run provides (poses and embeddings), a small fraction of it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .encoders import normalize_rows

KEYFRAMES_FILE = "keyframes.safetensors"


def field_fit(field_model, poses: np.ndarray, embeddings: np.ndarray, batch: int = 16384) -> np.ndarray:
    """Cosine between the field's mean direction and the embedding at every pose ``[N]`` (the field
    evaluated ``batch`` poses at a time; a mixture field: its best component's, as a query scores)."""
    z = normalize_rows(embeddings)
    if getattr(getattr(field_model, "cfg", None), "components", 1) > 1:
        from .mixture import SCORE_MIN_WEIGHT, scoring_directions

        mu, _, w = field_model.predict_mixture(poses, batch_size=batch)
        return np.einsum("ncd,nd->nc", scoring_directions(mu, w, SCORE_MIN_WEIGHT), z).max(1)
    mu, _ = field_model.predict(poses, batch_size=batch)
    return (normalize_rows(mu) * z).sum(1)


def select_keyframes(fit: np.ndarray, count: int) -> np.ndarray:
    """Indices of the ``count`` worst-fitted poses (lowest ``fit``; ties by index), sorted."""
    count = int(min(max(count, 0), len(fit)))
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    idx = np.argsort(fit, kind="stable")[:count]
    return np.sort(idx)


def save_keyframes(path: Path, poses: np.ndarray, embeddings: np.ndarray) -> None:
    """Poses (float32) and unit embeddings (fp16) as ``safetensors``."""
    from safetensors.numpy import save_file

    save_file({"poses": np.ascontiguousarray(poses, dtype=np.float32),
               "embeddings": np.ascontiguousarray(normalize_rows(embeddings).astype(np.float16))}, str(path))


def load_keyframes(path: Path, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """``(poses [M, 7] float64, embeddings [M, d] float32, unit rows)``; BundleError if malformed."""
    from safetensors.numpy import load_file

    from .errors import BundleError

    try:
        t = load_file(str(path))
        poses = np.asarray(t["poses"], dtype=np.float64)
        emb = np.asarray(t["embeddings"], dtype=np.float32)
    except Exception as e:  # noqa: BLE001 - a bad file is a bad bundle
        raise BundleError(f"{path}: cannot read the keyframes: {e}") from None
    if poses.ndim != 2 or poses.shape[1] != 7 or emb.shape != (len(poses), dim) or \
            not (np.all(np.isfinite(poses)) and np.all(np.isfinite(emb))):
        raise BundleError(f"{path}: keyframes must be poses [M, 7] and embeddings [M, {dim}] of finite numbers, "
                          f"got {poses.shape} and {emb.shape}")
    return poses, normalize_rows(emb)
