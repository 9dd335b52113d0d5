"""Splatting embeddings onto a 2-D grid of the floor (VLMaps / CoW style), shared by the grid
baseline (:class:`lamp_core.baselines.GridMap`) and the planner's optional splat region
(``PlannerConfig.coarse_splat_cell_m``).

Each camera's embedding is credited to the cells inside its view frustum (:func:`frustum_pairs`:
cell centre within ``range_m`` in the floor plane and within the horizontal field of view), with
occlusion where the world's buildings are known; a cell holds the mean of what it received
(:class:`SplatGrid`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix

from .config import require, require_nonneg, require_positive
from .errors import QueryError
from .geometry import segments_hit_boxes


@dataclass(frozen=True)
class GridConfig:
    """A VLMaps / CoW-style grid of mean embeddings."""

    cell_m: float = 0.5
    """Cell side (m)."""
    range_m: float = 20.0
    """A camera's embedding is credited to the cells whose centres lie within this distance
    (m, floor plane) inside its field of view. An image-level embedding does not say how far
    away what it shows is; the simulator's objects weigh little beyond ~20 m."""
    hfov_deg: float = 90.0
    """Horizontal field of view of the cameras (deg)."""
    occlusion: bool = True
    """Skip cells hidden behind a known building (needs the world's footprints)."""
    approach_m: float = 2.0
    """After the route to the node nearest the best cell, go on at most this far (m) towards
    the cell (the implicit map's fine stage keeps its goal within 2 m of a visited position)."""

    def __post_init__(self) -> None:
        require_positive(self, "cell_m", "range_m", "hfov_deg")
        require_nonneg(self, "approach_m")
        require(self.hfov_deg < 360, "GridConfig", "hfov_deg", self.hfov_deg, "must be < 360")


def frustum_pairs(positions: np.ndarray, yaws: np.ndarray, origin: np.ndarray, shape: tuple[int, int],
                  cfg: GridConfig, boxes: np.ndarray | None = None):
    """Yield ``(camera [P], cell [P])`` index arrays, chunk by chunk, of every cell inside a
    camera's splat frustum: the cell centre ``v`` (relative to the camera, floor plane) has
    ``|v| <= cfg.range_m`` and ``v · u >= |v| cos(hfov/2)`` (``u`` the unit heading of ``yaws
    [N]``: the bearing is within half the field of view), and (with ``boxes [B, 4]`` and
    ``cfg.occlusion``) the segment camera -> centre crosses no box interior
    (:func:`lamp_core.geometry.segments_hit_boxes`). Cells are ``iy * nx + ix`` of a grid of
    ``shape = (ny, nx)`` cells of side ``cfg.cell_m`` whose corner is ``origin [2]``."""
    ny, nx = shape
    c = cfg.cell_m
    pos = np.asarray(positions, dtype=np.float64)[:, :2]  # [N, 2]
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    w = int(math.ceil(cfg.range_m / c)) + 1
    oy, ox = np.mgrid[-w:w + 1, -w:w + 1]
    keep = np.hypot(ox, oy) * c <= cfg.range_m + 1.5 * c  # window offsets that can be in range
    ox, oy = ox[keep], oy[keep]  # [W]
    cos_half = math.cos(math.radians(cfg.hfov_deg) / 2)
    boxes = None if boxes is None or not cfg.occlusion else np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    step = max(1, 2_000_000 // len(ox))  # cameras per chunk: about 2M candidate cells
    for a in range(0, len(pos), step):
        p, yw = pos[a:a + step], yaws[a:a + step]
        base = np.floor((p - origin) / c).astype(np.int64)  # [C, 2] cell of the camera
        ix = base[:, :1] + ox[None]  # [C, W]
        iy = base[:, 1:] + oy[None]
        ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        cx = origin[0] + (ix + 0.5) * c - p[:, :1]
        cy = origin[1] + (iy + 0.5) * c - p[:, 1:]
        dist = np.sqrt(cx * cx + cy * cy)
        ok &= dist <= cfg.range_m
        ok &= cx * np.cos(yw)[:, None] + cy * np.sin(yw)[:, None] >= dist * cos_half
        cam, k = np.nonzero(ok)
        cell = iy[cam, k] * nx + ix[cam, k]
        if boxes is not None and len(boxes) and len(cam):
            lo, hi = p.min(0) - cfg.range_m, p.max(0) + cfg.range_m
            near = boxes[(boxes[:, 2] > lo[0]) & (boxes[:, 0] < hi[0]) & (boxes[:, 3] > lo[1]) & (boxes[:, 1] < hi[1])]
            if len(near):
                P = p[cam]  # [P, 2]
                Q = origin + (np.stack([cell % nx, cell // nx], 1) + 0.5) * c  # [P, 2] cell centres
                smin, smax = np.minimum(P, Q), np.maximum(P, Q)
                hidden = np.zeros(len(cam), dtype=bool)
                for b in near:  # exact test only where the segment's bounding box meets the building
                    j = np.flatnonzero(~hidden & (smin[:, 0] <= b[2]) & (smax[:, 0] >= b[0])
                                       & (smin[:, 1] <= b[3]) & (smax[:, 1] >= b[1]))
                    if len(j):
                        hidden[j[segments_hit_boxes(P[j], Q[j], b[None])]] = True
                cam, cell = cam[~hidden], cell[~hidden]
        yield cam + a, cell


def grid_shape(lo: np.ndarray, hi: np.ndarray, cell_m: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Corner and ``(ny, nx)`` of the grid of ``cell_m`` cells covering ``[lo, hi]`` (x, y)."""
    lo = np.asarray(lo, dtype=np.float64)[:2]
    span = np.maximum(np.asarray(hi, dtype=np.float64)[:2] - lo, cell_m)
    nx, ny = (int(v) for v in np.ceil(span / cell_m))
    return lo, (ny, nx)


def observation_counts(positions, yaws, lo, hi, cfg: GridConfig, boxes=None) -> np.ndarray:
    """Cameras that see each cell, ``[ny * nx]`` (int64)."""
    origin, shape = grid_shape(lo, hi, cfg.cell_m)
    counts = np.zeros(shape[0] * shape[1], dtype=np.int64)
    for _, cell in frustum_pairs(positions, yaws, origin, shape, cfg, boxes):
        counts += np.bincount(cell, minlength=len(counts))
    return counts


MAX_GRID_BUILD_BYTES = 8_000_000_000
"""Largest float32 accumulator :meth:`SplatGrid.build` allocates (cells x dimension x 4 bytes)."""


class SplatGrid:
    """Mean embeddings of the observed cells of a 2-D grid of the floor."""

    def __init__(self, origin: np.ndarray, shape: tuple[int, int], cells: np.ndarray, emb: np.ndarray,
                 counts: np.ndarray, cfg: GridConfig, height: float):
        self.origin, self.shape, self.cfg = np.asarray(origin, dtype=np.float64), shape, cfg
        self.cells = np.asarray(cells, dtype=np.int64)  # [C] observed cells, ascending
        self.emb = np.asarray(emb, dtype=np.float32)  # [C, d] unit
        self.counts = np.asarray(counts, dtype=np.int64)  # [C] observations per cell
        self.dim = int(self.emb.shape[1])
        self.height = float(height)
        nx = shape[1]
        self.centres = self.origin + (np.stack([self.cells % nx, self.cells // nx], 1) + 0.5) * cfg.cell_m  # [C, 2]

    @property
    def n_cells(self) -> int:
        return int(len(self.cells))

    @classmethod
    def build(cls, positions: np.ndarray, yaws: np.ndarray, emb: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              cfg: GridConfig | None = None, boxes: np.ndarray | None = None,
              max_cells: int | None = None, progress: bool = False, *, cam_weight: np.ndarray | None = None,
              points: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
              **extra) -> "SplatGrid":
        """Splat ``emb [N, d]`` of cameras at ``positions [N, 3]`` looking along ``yaws [N]``
        over a grid covering ``[lo, hi]``. ``max_cells`` keeps only that many observed cells
        (the most observed; ties to the lower index): memory matching. ``cam_weight [N]``: each
        camera's frustum cells get ``cam_weight · emb`` (default 1). ``points = (xy [P, 2], item
        [P], weight [P], items [T, d])``: observations at known floor positions (with depth),
        ``weight · items[item]`` credited to the one cell holding each (those outside the grid
        are dropped). ``extra`` goes to the constructor (a subclass's own arguments)."""
        cfg = cfg or GridConfig()
        origin, shape = grid_shape(lo, hi, cfg.cell_m)
        n_cells = shape[0] * shape[1]
        emb = np.asarray(emb, dtype=np.float32)
        need = n_cells * emb.shape[1] * 4
        if need > MAX_GRID_BUILD_BYTES:
            raise QueryError(f"a {shape[1]} x {shape[0]} grid of {cfg.cell_m:g} m cells needs {need / 1e9:.1f} GB "
                             f"to build (limit {MAX_GRID_BUILD_BYTES / 1e9:.0f} GB): use a coarser cell_m",
                             code="NO_BASELINE")
        sums = np.zeros((n_cells, emb.shape[1]), dtype=np.float32)
        counts = np.zeros(n_cells, dtype=np.int64)
        chunks = frustum_pairs(positions, yaws, origin, shape, cfg, boxes)
        if progress:
            from tqdm.auto import tqdm

            chunks = tqdm(chunks, desc=f"grid splat {cfg.cell_m:g} m", leave=False, mininterval=1.0)
        for cam, cell in chunks:
            if not len(cam):
                continue
            uc, local = np.unique(cell, return_inverse=True)
            c0 = int(cam.min())
            w = np.ones(len(cam), np.float32) if cam_weight is None else np.asarray(cam_weight, np.float32)[cam]
            A = csr_matrix((w, (local, cam - c0)), shape=(len(uc), int(cam.max()) - c0 + 1))
            sums[uc] += A @ emb[c0:int(cam.max()) + 1]
            counts[uc] += np.bincount(local, minlength=len(uc))
        if points is not None and len(points[0]):
            xy, item, pw, items = points
            ij = np.floor((np.asarray(xy, dtype=np.float64) - origin) / cfg.cell_m).astype(np.int64)  # [P, 2]
            inside = (ij[:, 0] >= 0) & (ij[:, 0] < shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[0])
            cell = ij[inside, 1] * shape[1] + ij[inside, 0]
            uc, local = np.unique(cell, return_inverse=True)
            items = np.asarray(items, dtype=np.float32)
            A = csr_matrix((np.asarray(pw, np.float32)[inside], (local, np.asarray(item)[inside])),
                           shape=(len(uc), len(items)))
            sums[uc] += A @ items
            counts[uc] += np.bincount(local, minlength=len(uc))
        seen = np.flatnonzero(counts > 0)
        if max_cells is not None and len(seen) > max_cells:
            order = np.lexsort((seen, -counts[seen]))[:max_cells]
            seen = np.sort(seen[order])
        if len(seen) == 0:
            raise QueryError("no grid cell is inside any camera's view", code="NO_BASELINE")
        e = sums[seen]
        e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
        return cls(origin, shape, seen, e, counts[seen], cfg, float(np.median(np.asarray(positions)[:, 2])), **extra)
