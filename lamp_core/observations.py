"""Per-object observations: an optional part of a capture (``observations.npz``) that says
*where* in each camera's view its content was, as a depth camera with a per-object detector
would (VLMaps projects per-pixel features with depth). The default build ignores it: the
implicit map trains on the image-level embeddings only, as in the paper. The grid baseline
that localises (:meth:`lamp_core.baselines.GridMap.build_observed`) splats it.

One row per (camera, visible object): the camera's row in ``poses.csv``, the object's
bearing (rad, counter-clockwise from the camera's optical axis, floor plane) and range
(m, floor plane, to its centre), its weight in that camera's image-level mixture and the
row of its embedding in the item table ``items [T, d]``. Per camera: its background
(ground and facade items, the facade's image fraction) and the background's weight. The
simulator writes it (``lamp sim --object-observations``; the benchmark's sites always);
a real site would need a detector and depth to make one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LampError

OBSERVATIONS_FILE = "observations.npz"
OBSERVATIONS_FORMAT = "lamp-observations/1"
PER_ROW = ("camera", "item", "bearing", "range_m", "weight")
PER_CAMERA = ("ground", "facade", "facade_frac")


@dataclass
class Observations:
    """Per-object observations of a capture (see the module docstring)."""

    camera: np.ndarray
    """``[P]`` int32 row of the observing camera in poses.csv."""
    item: np.ndarray
    """``[P]`` int32 row of the observed object's embedding in ``items``."""
    bearing: np.ndarray
    """``[P]`` float32 rad, counter-clockwise from the optical axis (floor plane)."""
    range_m: np.ndarray
    """``[P]`` float32 m, floor-plane distance from the camera to the object's centre."""
    weight: np.ndarray
    """``[P]`` float32 the object's weight in the camera's image-level mixture."""
    items: np.ndarray
    """``[T, d]`` float32 embeddings (objects' descriptions, then backgrounds)."""
    ground: np.ndarray
    """``[N]`` int32 item of each camera's ground."""
    facade: np.ndarray
    """``[N]`` int32 item of each camera's facade (-1: none in range)."""
    facade_frac: np.ndarray
    """``[N]`` float32 the facade's share of the background."""
    background_weight: float
    """Weight of the background term in the image-level mixture."""

    def __post_init__(self) -> None:
        for k in PER_ROW:
            setattr(self, k, np.asarray(getattr(self, k)).reshape(-1))
        for k in PER_CAMERA:
            setattr(self, k, np.asarray(getattr(self, k)).reshape(-1))
        self.items = np.asarray(self.items, dtype=np.float32)
        P, N = len(self.camera), len(self.ground)
        bad = [k for k in PER_ROW if len(getattr(self, k)) != P] + [k for k in PER_CAMERA if len(getattr(self, k)) != N]
        if bad or self.items.ndim != 2:
            raise LampError(f"observations: arrays {bad or ['items']} have the wrong length or shape "
                            f"({P} observations, {N} cameras, items {self.items.shape})", code="BAD_OBSERVATIONS")
        T = len(self.items)
        checks = {"camera": (self.camera, N), "item": (self.item, T), "ground": (self.ground, T)}
        for k, (a, hi) in checks.items():
            if len(a) and (a.min() < 0 or a.max() >= hi):
                raise LampError(f"observations: {k} indices outside [0, {hi})", code="BAD_OBSERVATIONS")
        if len(self.facade) and (self.facade.min() < -1 or self.facade.max() >= T):
            raise LampError(f"observations: facade indices outside [-1, {T})", code="BAD_OBSERVATIONS")

    @property
    def num_cameras(self) -> int:
        return int(len(self.ground))

    @property
    def dim(self) -> int:
        return int(self.items.shape[1])

    def background_vectors(self) -> np.ndarray:
        """``[N, d]`` float32 each camera's background ``(1 - f) e(ground) + f e(facade)``."""
        f = np.where(self.facade >= 0, self.facade_frac, 0.0).astype(np.float32)[:, None]
        out = (1.0 - f) * self.items[self.ground]
        has = self.facade >= 0
        out[has] += f[has] * self.items[self.facade[has]]
        return out

    def points(self, positions: np.ndarray, yaws: np.ndarray) -> np.ndarray:
        """``[P, 2]`` floor-plane positions of the observed objects, from the cameras' ``positions
        [N, 3]`` and optical-axis headings ``yaws [N]`` (bearing and range: the depth)."""
        pos = np.asarray(positions, dtype=np.float64)[self.camera, :2]
        a = np.asarray(yaws, dtype=np.float64)[self.camera] + self.bearing.astype(np.float64)
        return pos + self.range_m.astype(np.float64)[:, None] * np.stack([np.cos(a), np.sin(a)], 1)


def write_observations(obs: Observations, directory: str | os.PathLike) -> Path:
    """Write ``observations.npz`` into ``directory`` (a capture being staged; the caller's rename
    makes it atomic)."""
    p = Path(directory) / OBSERVATIONS_FILE
    np.savez_compressed(p, format=np.array(OBSERVATIONS_FORMAT), camera=obs.camera.astype(np.int32),
                        item=obs.item.astype(np.int32), bearing=obs.bearing.astype(np.float32),
                        range_m=obs.range_m.astype(np.float32), weight=obs.weight.astype(np.float32),
                        items=obs.items.astype(np.float32), ground=obs.ground.astype(np.int32),
                        facade=obs.facade.astype(np.int32), facade_frac=obs.facade_frac.astype(np.float32),
                        background_weight=np.array(obs.background_weight, dtype=np.float64))
    return p


def read_observations(capture_dir: str | os.PathLike) -> Observations | None:
    """The capture's per-object observations, or None when it has none (the file is optional)."""
    p = Path(capture_dir) / OBSERVATIONS_FILE
    if not p.is_file():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            fmt = str(z["format"]) if "format" in z.files else None
            if fmt != OBSERVATIONS_FORMAT:
                raise LampError(f"{p}: format {fmt!r}, expected {OBSERVATIONS_FORMAT!r}", code="BAD_OBSERVATIONS")
            missing = [k for k in (*PER_ROW, *PER_CAMERA, "items", "background_weight") if k not in z.files]
            if missing:
                raise LampError(f"{p}: missing arrays {missing}", code="BAD_OBSERVATIONS")
            return Observations(**{k: z[k] for k in (*PER_ROW, *PER_CAMERA, "items")},
                                background_weight=float(z["background_weight"]))
    except (OSError, ValueError) as e:
        raise LampError(f"{p}: cannot read observations: {e}", code="BAD_OBSERVATIONS") from None
