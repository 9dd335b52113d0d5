"""Similarity heatmaps from field values cached on a grid.

A heatmap asks "how well does a camera at each cell of the level see the goal?": the best
cosine, over a few camera headings, between the field's mean ``μ(x)`` at that cell and the
goal embedding. Evaluating the field there costs ``cells × headings`` forward passes (about
a second, and half a gigabyte, for a full-size grid), but ``μ`` does not depend on the goal:
:class:`FieldGrid` evaluates it once per grid and keeps ``[cells, headings, d]``, so each
further heatmap is one matrix-vector product (milliseconds).

Memory is part of the design: a grid is coarsened (its cell size raised by 1.25× steps)
until its cached values fit ``max_bytes`` (and it has at most ``max_cells`` cells), and
:class:`GridCache` keeps recent grids within a total byte budget, evicting the least
recently used. Two requests for the same grid compute it once.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .config import require, require_int
from .errors import QueryError


@dataclass(frozen=True)
class GridConfig:
    """Limits of heatmap grids and their cache."""

    max_bytes: int = 64 << 20
    """Largest cached field values of one grid (bytes: cells × headings × dim × 4); the grid
    is coarsened until it fits. This bounds one request's memory."""
    cache_bytes: int = 160 << 20
    """Total bytes of the grids kept (least recently used evicted first)."""
    headings: int = 4
    """Camera headings per cell, evenly spaced from yaw 0 (a 4-camera rig's 90° steps)."""

    def __post_init__(self) -> None:
        require_int(self, "max_bytes", "cache_bytes", "headings")
        require(self.cache_bytes >= self.max_bytes, "GridConfig", "cache_bytes", self.cache_bytes,
                f"must be >= max_bytes ({self.max_bytes}) so that one grid fits")


@dataclass(frozen=True)
class GridSpec:
    """Where the cameras of a grid are: cell centres ``x0 + (i + ½)·res``, at ``height``."""

    x0: float
    y0: float
    resolution: float
    nx: int
    ny: int
    height: float
    pitch: float
    headings: int

    @property
    def cells(self) -> int:
        return self.nx * self.ny

    @property
    def xs(self) -> np.ndarray:
        return self.x0 + (np.arange(self.nx) + 0.5) * self.resolution  # [W]

    @property
    def ys(self) -> np.ndarray:
        return self.y0 + (np.arange(self.ny) + 0.5) * self.resolution  # [H]

    def nbytes(self, dim: int) -> int:
        """Bytes of the cached field means of this grid (float32)."""
        return self.cells * self.headings * dim * 4


def grid_spec(lo: np.ndarray, hi: np.ndarray, *, resolution: float, max_cells: int, max_bytes: int,
              dim: int, height: float, pitch: float, headings: int) -> GridSpec:
    """The grid over the x-y box ``[lo, hi]``: cell size ``resolution``, raised by 1.25× steps
    until it has at most ``max_cells`` cells whose cached values fit ``max_bytes``."""
    res = float(resolution)
    if not math.isfinite(res) or res <= 0:
        raise QueryError(f"heatmap resolution must be a finite number > 0, got {resolution}",
                         code="BAD_HEATMAP", pointer="/query/resolution")
    if not math.isfinite(height):
        raise QueryError(f"heatmap height must be finite, got {height}", code="BAD_HEATMAP",
                         pointer="/query/height")
    if not isinstance(max_cells, int) or max_cells < 1:
        raise QueryError(f"max_cells must be an integer >= 1, got {max_cells!r}", code="BAD_HEATMAP",
                         pointer="/query/max_cells")
    cells_cap = max(1, min(max_cells, max_bytes // (headings * dim * 4)))
    span = np.maximum(np.asarray(hi[:2], float) - np.asarray(lo[:2], float), 0.0)
    span = np.maximum(span, res)
    while np.prod(np.ceil(span / res)) > cells_cap:
        res *= 1.25
        span = np.maximum(span, res)
    nx, ny = (int(v) for v in np.ceil(span / res))
    return GridSpec(float(lo[0]), float(lo[1]), res, nx, ny, float(height), float(pitch), int(headings))


class FieldGrid:
    """The field's means ``μ`` at every cell and heading of a :class:`GridSpec`: ``[C, H, d]``."""

    def __init__(self, spec: GridSpec, mu: np.ndarray):
        self.spec = spec
        self.mu = np.ascontiguousarray(mu, dtype=np.float32).reshape(spec.cells, spec.headings, -1)  # [C, H, d]

    @classmethod
    def evaluate(cls, field, spec: GridSpec, batch_size: int = 8192) -> "FieldGrid":
        from .geometry import camera_quat_from_yaw, canonicalize_quat

        yaws = np.arange(spec.headings) * 2 * np.pi / spec.headings
        quats = canonicalize_quat(camera_quat_from_yaw(yaws, np.full(spec.headings, spec.pitch)))  # [H, 4]
        X, Y = np.meshgrid(spec.xs, spec.ys)  # [ny, nx], row-major cells
        pos = np.stack([X.ravel(), Y.ravel(), np.full(X.size, spec.height)], 1)  # [C, 3]
        P = np.concatenate([np.repeat(pos, spec.headings, 0), np.tile(quats, (len(pos), 1))], 1)  # [C*H, 7]
        mu, _ = field.predict(P, batch_size=batch_size)  # [C*H, d]
        return cls(spec, mu)

    @property
    def nbytes(self) -> int:
        return int(self.mu.nbytes)

    def similarity(self, z: np.ndarray) -> np.ndarray:
        """Best cosine over the headings at every cell, ``[ny, nx]`` float32, for unit ``z [d]``."""
        s = self.mu.reshape(-1, self.mu.shape[-1]) @ np.asarray(z, dtype=np.float32)  # [C*H]
        return s.reshape(self.spec.cells, self.spec.headings).max(1).reshape(self.spec.ny, self.spec.nx)


class GridCache:
    """Thread-safe LRU of :class:`FieldGrid` within ``budget`` bytes; one computation per key."""

    def __init__(self, budget: int):
        self.budget = int(budget)
        self._grids: OrderedDict[GridSpec, FieldGrid] = OrderedDict()
        self._lock = threading.Lock()
        self._pending: dict[GridSpec, threading.Lock] = {}
        self.hits = 0
        self.misses = 0

    @property
    def nbytes(self) -> int:
        with self._lock:
            return sum(g.nbytes for g in self._grids.values())

    def _hit(self, spec: GridSpec) -> FieldGrid | None:
        """The cached grid (marked most recently used) or None; call with ``_lock`` held."""
        hit = self._grids.get(spec)
        if hit is not None:
            self._grids.move_to_end(spec)
            self.hits += 1
        return hit

    def get(self, spec: GridSpec, compute: Callable[[GridSpec], FieldGrid]) -> FieldGrid:
        with self._lock:
            hit = self._hit(spec)
            if hit is not None:
                return hit
            key_lock = self._pending.setdefault(spec, threading.Lock())
        with key_lock:  # a second caller for this grid waits for the first one's result
            with self._lock:
                hit = self._hit(spec)
                if hit is not None:
                    return hit
            grid = compute(spec)
            with self._lock:
                self.misses += 1
                self._grids[spec] = grid
                self._pending.pop(spec, None)
                while len(self._grids) > 1 and sum(g.nbytes for g in self._grids.values()) > self.budget:
                    self._grids.popitem(last=False)
        return grid

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"grids": len(self._grids), "bytes": sum(g.nbytes for g in self._grids.values()),
                    "budget_bytes": self.budget, "hits": self.hits, "misses": self.misses}
