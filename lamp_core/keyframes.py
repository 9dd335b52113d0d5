"""Keyframe memory: the capture poses whose embeddings the field explains worst, kept as they are.

A neural field smooths: what few poses saw (a small object glimpsed from two or three places)
is averaged away with what their neighbours saw. At build time the field is evaluated at every
capture pose; the ``count`` poses of lowest cosine between the field's mean direction and the
pose's own embedding are the ones it fits worst, and their pose and embedding (fp16) go into
the bundle as ``keyframes.safetensors``. The coarse stage scores them beside the field
(:class:`lamp_core.planner.Planner`): a keyframe whose embedding matches the goal better than
the field's best pose by ``PlannerConfig.keyframe_margin`` becomes the goal. What is stored is
what a robot run provides (poses and embeddings), a small fraction of it.

Two opt-in variants of the choice (``BuildConfig.keyframe_fit`` / ``keyframe_spread_m``):
``fit="best"`` rates a mixture field's pose by its best component instead of its dominant one, so
the views a minor component explains do not take the memory's places; ``spread_m > 0`` skips a
worst-fitted pose that lies within ``spread_m`` of an already kept keyframe whose embedding it
nearly repeats (cosine above ``spread_cos``), so the same count covers more distinct views.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .encoders import normalize_rows

KEYFRAMES_FILE = "keyframes.safetensors"


KEYFRAME_FITS = ("dominant", "best")
"""How :func:`field_fit` rates a mixture field's pose: "dominant" (the components a query scores,
``lamp_core.mixture.SCORE_MIN_WEIGHT``; the default) or "best" (its best component). One-component
fields: the same."""


def field_fit(field_model, poses: np.ndarray, embeddings: np.ndarray, batch: int = 16384,
              fit: str = "dominant") -> np.ndarray:
    """Cosine between the field's mean direction and the embedding at every pose ``[N]`` (the field
    evaluated ``batch`` poses at a time; a mixture field: the best of the components that score a
    query (``fit="dominant"``) or of all its components (``fit="best"``))."""
    if fit not in KEYFRAME_FITS:
        raise ValueError(f"keyframe fit {fit!r}: must be one of {KEYFRAME_FITS}")
    z = normalize_rows(embeddings)
    if getattr(getattr(field_model, "cfg", None), "components", 1) > 1:
        from .mixture import SCORE_MIN_WEIGHT, scoring_directions

        mu, _, w = field_model.predict_mixture(poses, batch_size=batch)
        dirs = scoring_directions(mu, w, SCORE_MIN_WEIGHT) if fit == "dominant" else np.asarray(mu, np.float32)
        return np.einsum("ncd,nd->nc", dirs, z).max(1)
    mu, _ = field_model.predict(poses, batch_size=batch)
    return (normalize_rows(mu) * z).sum(1)


def select_keyframes(fit: np.ndarray, count: int, positions: np.ndarray | None = None,
                     embeddings: np.ndarray | None = None, spread_m: float = 0.0,
                     spread_cos: float = 0.95) -> np.ndarray:
    """Indices of the ``count`` worst-fitted poses (lowest ``fit``; ties by index), sorted.

    With ``spread_m > 0`` (and ``positions [N, >=2]``, ``embeddings [N, d]``) the poses are taken
    worst first, skipping one within ``spread_m`` (floor plane) of a kept pose whose embedding has a
    cosine above ``spread_cos`` with it; when fewer than ``count`` pass, the skipped ones fill the
    rest, worst first, so the count (and the bytes) stay the same."""
    count = int(min(max(count, 0), len(fit)))
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(fit, kind="stable")
    if spread_m <= 0:
        return np.sort(order[:count])
    if positions is None or embeddings is None or len(positions) != len(fit) or len(embeddings) != len(fit):
        raise ValueError("select_keyframes: spread_m > 0 needs positions and embeddings of every pose")
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    z = normalize_rows(np.asarray(embeddings, dtype=np.float32))
    cells: dict[tuple[int, int], list[int]] = {}
    kept: list[int] = []
    skipped: list[int] = []
    for i in order:
        cx, cy = (int(v) for v in np.floor(xy[i] / spread_m))
        near = [j for dx in (-1, 0, 1) for dy in (-1, 0, 1) for j in cells.get((cx + dx, cy + dy), ())]
        if near:
            nj = np.asarray(near)
            close = np.hypot(*(xy[nj] - xy[i]).T) <= spread_m
            if close.any() and float((z[nj[close]] @ z[i]).max()) > spread_cos:
                skipped.append(int(i))
                continue
        kept.append(int(i))
        cells.setdefault((cx, cy), []).append(int(i))
        if len(kept) == count:
            break
    return np.sort(np.asarray(kept + skipped[:count - len(kept)], dtype=np.int64))


def keyframe_choice_meta(cfg) -> dict:
    """The non-default keyframe choice settings of a ``BuildConfig`` as ``bundle.json`` records them
    (``keyframes.fit`` / ``spread_m`` / ``spread_cos``; nothing for the default choice, so a default
    build's metadata is unchanged)."""
    out: dict = {}
    if cfg.keyframe_fit != "dominant":
        out["fit"] = cfg.keyframe_fit
    if cfg.keyframe_spread_m > 0:
        out.update(spread_m=float(cfg.keyframe_spread_m), spread_cos=float(cfg.keyframe_spread_cos))
    return out


def save_keyframes(path: Path, poses: np.ndarray, embeddings: np.ndarray) -> None:
    """Poses (float32) and unit embeddings (fp16) as ``safetensors``."""
    from safetensors.numpy import save_file

    save_file({"poses": np.ascontiguousarray(poses, dtype=np.float32),
               "embeddings": np.ascontiguousarray(normalize_rows(embeddings).astype(np.float16))}, str(path))


def load_keyframes(path: Path, dim: int, *, half: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(poses [M, 7] float64, embeddings [M, d] float32, unit rows)``; BundleError if malformed.
    ``half``: the embeddings as float16 (the unit rows rounded, as a served map holds them), made
    :data:`LOAD_CHUNK` rows at a time: a campus bundle's load peaked 7 MiB higher through the float32
    copies of all rows."""
    from safetensors.numpy import load_file

    from .errors import BundleError

    try:
        t = load_file(str(path))
        poses = np.asarray(t["poses"], dtype=np.float64)
        raw = t["embeddings"]
    except Exception as e:  # noqa: BLE001 - a bad file is a bad bundle
        raise BundleError(f"{path}: cannot read the keyframes: {e}") from None
    if poses.ndim != 2 or poses.shape[1] != 7 or raw.shape != (len(poses), dim) or \
            not (np.all(np.isfinite(poses)) and all(np.all(np.isfinite(raw[a:a + LOAD_CHUNK]))
                                                    for a in range(0, len(raw), LOAD_CHUNK))):
        raise BundleError(f"{path}: keyframes must be poses [M, 7] and embeddings [M, {dim}] of finite numbers, "
                          f"got {poses.shape} and {raw.shape}")
    if not half:
        return poses, normalize_rows(np.asarray(raw, dtype=np.float32))
    out = np.empty(raw.shape, dtype=np.float16)
    for a in range(0, len(raw), LOAD_CHUNK):  # rows are normalised one by one: the same values as all at once
        out[a:a + LOAD_CHUNK] = normalize_rows(np.asarray(raw[a:a + LOAD_CHUNK], dtype=np.float32))
    return poses, out


LOAD_CHUNK = 512
"""Keyframe rows converted at a time by :func:`load_keyframes` (``half``)."""
