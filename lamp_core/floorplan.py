"""A level's floor plan: a 2-D occupancy grid in the ROS 2 Nav2 ``map_server`` format.

A Nav2 map is a YAML file plus an image (PGM, PNG, ...)::

    image: map.pgm            # relative to the YAML file
    mode: trinary             # trinary | scale | raw (default trinary)
    resolution: 0.05          # metres per pixel
    origin: [-10.0, -5.0, 0.0]  # 2-D pose (x, y, yaw) of the LOWER-LEFT pixel, map frame
    negate: 0                 # 1: white means occupied
    occupied_thresh: 0.65
    free_thresh: 0.196

As in Nav2's ``map_io``: a pixel's shade ``s`` is the mean of its colour channels over 255;
its occupancy probability is ``p = 1 - s`` (``p = s`` when ``negate``); ``p >
occupied_thresh`` is occupied (100), ``p < free_thresh`` is free (0), anything between is
unknown (-1) in ``trinary`` mode and a scaled value in ``scale`` mode (where a transparent
pixel is unknown); ``raw`` mode takes ``round(255 s)`` as the value (0..100, else unknown).
Image row 0 is the *top* of the map (largest y): the grid here is stored in
``nav_msgs/OccupancyGrid`` order, row 0 at the origin (smallest y), so
``grid[i, j]`` is the cell whose centre is ``origin + R(yaw) · ((j + ½)·res, (i + ½)·res)``.

Plans are written back as trinary PGM (254 free, 0 occupied, 205 unknown, thresholds 0.65 /
0.196), which Nav2 reads to the same grid.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import LampError
from .fsio import atomic_write_bytes

FREE, OCCUPIED, UNKNOWN = 0, 100, -1
MODES = ("trinary", "scale", "raw")
MAX_CELLS = 25_000_000
"""Largest plan accepted (cells): a 5000 x 5000 image."""
YAML_NAME, IMAGE_NAME = "map.yaml", "map.pgm"
"""File names the simulator and the importer write (Nav2's ``map_saver`` defaults)."""


class FloorPlanError(LampError, ValueError):
    """A Nav2 map that cannot be read (names the file and the key)."""

    code = "BAD_FLOORPLAN"


@dataclass(frozen=True)
class FloorPlan:
    """An occupancy grid ``grid [H, W]`` int8 (0 free, 100 occupied, -1 unknown, 1..99 as
    Nav2 scale mode), row 0 at the origin (smallest y), in the level's ``map`` frame."""

    grid: np.ndarray
    """``[H, W]`` int8, ``nav_msgs/OccupancyGrid`` order (row 0 = bottom of the image)."""
    resolution: float
    """Cell side (m)."""
    origin: tuple[float, float, float]
    """``(x, y, yaw)`` of the lower-left corner of cell ``[0, 0]`` (m, m, rad), as Nav2's ``origin``."""
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    source: dict[str, Any] = field(default_factory=dict)
    """Where it came from (``{"format": "nav2", "yaml": ..., "mode": ...}``); informational."""

    def __post_init__(self) -> None:
        g = np.asarray(self.grid)
        if g.ndim != 2 or g.size == 0:
            raise FloorPlanError(f"floor plan grid must be a non-empty [H, W] array, got shape {g.shape}")
        if g.size > MAX_CELLS:
            raise FloorPlanError(f"floor plan has {g.shape[1]} x {g.shape[0]} cells, more than {MAX_CELLS}")
        if not (isinstance(self.resolution, (int, float)) and math.isfinite(self.resolution)
                and self.resolution > 0):
            raise FloorPlanError(f"floor plan resolution must be a finite number > 0, got {self.resolution!r}")
        o = tuple(float(v) for v in self.origin)
        if len(o) != 3 or not all(math.isfinite(v) for v in o):
            raise FloorPlanError(f"floor plan origin must be 3 finite numbers [x, y, yaw], got {self.origin!r}")
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "grid", np.ascontiguousarray(g, dtype=np.int8))

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape  # type: ignore[return-value]

    @property
    def size_m(self) -> tuple[float, float]:
        """``(width along the map's x, height along its y)`` in metres."""
        h, w = self.grid.shape
        return w * self.resolution, h * self.resolution

    def _rot(self) -> np.ndarray:
        c, s = math.cos(self.origin[2]), math.sin(self.origin[2])
        return np.array([[c, -s], [s, c]])

    def centre_xy(self) -> np.ndarray:
        """World ``[2]`` centre of the plan's rectangle."""
        w, h = self.size_m
        return np.array(self.origin[:2]) + self._rot() @ np.array([w / 2, h / 2])

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World ``(x [H, W], y [H, W])`` of every cell centre."""
        h, w = self.grid.shape
        jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        local = np.stack([jj.ravel(), ii.ravel()], 0) * self.resolution  # [2, H*W]
        xy = self._rot() @ local + np.array(self.origin[:2])[:, None]
        return xy[0].reshape(h, w), xy[1].reshape(h, w)

    def world_to_cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``xy [N, 2]`` world -> ``(row [N], col [N], inside [N])`` (row/col clipped where outside)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2) - np.array(self.origin[:2])
        local = p @ self._rot()  # R^T p, row vectors
        col = np.floor(local[:, 0] / self.resolution).astype(np.int64)
        row = np.floor(local[:, 1] / self.resolution).astype(np.int64)
        h, w = self.grid.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return np.clip(row, 0, h - 1), np.clip(col, 0, w - 1), inside

    def free_mask(self) -> np.ndarray:
        """``[H, W]`` bool: cells Nav2 treats as free."""
        return self.grid == FREE

    def occupied_mask(self) -> np.ndarray:
        return self.grid >= int(round(100 * self.occupied_thresh))

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """``[N]`` bool: the world points ``xy [N, 2]`` fall on free cells (outside the plan: False)."""
        row, col, inside = self.world_to_cell(xy)
        return inside & self.free_mask()[row, col]

    def to_meta(self) -> dict[str, Any]:
        h, w = self.grid.shape
        return {"width": int(w), "height": int(h), "resolution": self.resolution, "origin": list(self.origin),
                "free_cells": int(self.free_mask().sum()), "occupied_cells": int(self.occupied_mask().sum()),
                "source": self.source}


# ---------------------------------------------------------------------- Nav2 files
def _yaml_load(path: Path) -> dict:
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise FloorPlanError(f"{path}: the map YAML is not UTF-8 text") from None
    except OSError as e:
        raise FloorPlanError(f"{path}: cannot read the map YAML: {e}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise FloorPlanError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise FloorPlanError(f"{path}: a Nav2 map YAML is a mapping (image, resolution, origin, ...)")
    return data


def _number(data: dict, key: str, path: Path, default: float | None = None) -> float:
    if key not in data:
        if default is None:
            raise FloorPlanError(f"{path}: missing key {key!r}")
        return default
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FloorPlanError(f"{path}: {key} = {v!r} is not a finite number")
    return float(v)


def read_nav2_map(yaml_path: str | os.PathLike, image_path: str | os.PathLike | None = None) -> FloorPlan:
    """Read a Nav2 ``map.yaml`` and its image (``image_path`` overrides the YAML's ``image``,
    e.g. for an upload) into a :class:`FloorPlan`, exactly as Nav2's ``map_io`` would."""
    path = Path(yaml_path)
    data = _yaml_load(path)
    res = _number(data, "resolution", path)
    if res <= 0:
        raise FloorPlanError(f"{path}: resolution = {res} must be > 0 (metres per pixel)")
    origin = data.get("origin")
    if not isinstance(origin, (list, tuple)) or len(origin) != 3 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in origin):
        raise FloorPlanError(f"{path}: origin = {origin!r} must be [x, y, yaw] (3 finite numbers)")
    negate = data.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise FloorPlanError(f"{path}: negate = {negate!r} must be 0 or 1")
    occ_t = _number(data, "occupied_thresh", path, 0.65)
    free_t = _number(data, "free_thresh", path, 0.25)
    if not 0.0 <= free_t <= occ_t <= 1.0:
        raise FloorPlanError(f"{path}: need 0 <= free_thresh ({free_t}) <= occupied_thresh ({occ_t}) <= 1")
    mode = str(data.get("mode", "trinary")).lower()
    if mode not in MODES:
        raise FloorPlanError(f"{path}: mode = {mode!r}; Nav2 modes are {', '.join(MODES)}")
    if image_path is None:
        image = data.get("image")
        if not isinstance(image, str) or not image:
            raise FloorPlanError(f"{path}: missing key 'image' (the occupancy image, relative to the YAML)")
        image_path = Path(image) if Path(image).is_absolute() else path.parent / image
    grid = occupancy_from_image(Path(image_path), mode=mode, negate=bool(negate), occupied_thresh=occ_t,
                                free_thresh=free_t)
    return FloorPlan(grid=grid, resolution=res, origin=tuple(float(v) for v in origin),  # type: ignore[arg-type]
                     occupied_thresh=occ_t, free_thresh=free_t,
                     source={"format": "nav2", "yaml": path.name, "image": Path(image_path).name, "mode": mode,
                             "negate": int(bool(negate))})


def occupancy_from_image(image_path: Path, *, mode: str = "trinary", negate: bool = False,
                         occupied_thresh: float = 0.65, free_thresh: float = 0.25) -> np.ndarray:
    """Nav2 ``map_io`` pixel rule: image -> ``[H, W]`` int8 grid, row 0 = the image's bottom row."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(image_path) as im:
            w, h = im.size
            if w * h > MAX_CELLS:
                raise FloorPlanError(f"{image_path}: {w} x {h} pixels is more than {MAX_CELLS} cells")
            has_alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
            rgba = np.asarray(im.convert("RGBA"))  # [H, W, 4] uint8 (float64 of it was 8x the bytes at load)
    except FloorPlanError:
        raise
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise FloorPlanError(f"{image_path}: cannot read the map image: {e}") from None
    # The channels' mean as float64, computed as numpy's mean of them would be (an exact integer sum / 3).
    shade = rgba[..., :3].sum(-1, dtype=np.int32).astype(np.float64)
    shade /= 3.0
    shade /= 255.0  # [H, W] in [0, 1]
    occ = shade if negate else 1.0 - shade
    out = np.full(shade.shape, UNKNOWN, dtype=np.int16)
    if mode == "raw":
        v = np.round(shade * 255.0)
        ok = (v >= FREE) & (v <= OCCUPIED)
        out[ok] = v[ok]
    else:
        out[occ > occupied_thresh] = OCCUPIED
        out[occ < free_thresh] = FREE
        if mode == "scale":
            mid = (occ >= free_thresh) & (occ <= occupied_thresh)
            span = max(occupied_thresh - free_thresh, 1e-12)
            out[mid] = np.rint((occ[mid] - free_thresh) / span * 100.0)
            if has_alpha:
                out[rgba[..., 3] < 255] = UNKNOWN
    return out[::-1].astype(np.int8)  # image row 0 is the top (largest y): flip to grid order


def trinary_image(plan: FloorPlan) -> np.ndarray:
    """``[H, W]`` uint8 trinary image as Nav2's ``map_saver`` writes it (row 0 = top):
    254 free, 0 occupied, 205 unknown."""
    img = np.full(plan.grid.shape, 205, dtype=np.uint8)
    img[plan.free_mask()] = 254
    img[plan.occupied_mask()] = 0
    return img[::-1]


def write_nav2_map(plan: FloorPlan, out_dir: str | os.PathLike, *, yaml_name: str = YAML_NAME,
                   image_name: str = IMAGE_NAME) -> Path:
    """Write ``plan`` as a Nav2 trinary map (``yaml_name`` + ``image_name`` in ``out_dir``), each
    file atomically; returns the YAML's path. The image is PGM (P5, as Nav2's ``map_saver``
    writes it) or PNG, by ``image_name``'s suffix; Nav2 reads both."""
    import yaml
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    body = {"image": image_name, "mode": "trinary", "resolution": plan.resolution,
            "origin": [float(v) for v in plan.origin], "negate": 0, "occupied_thresh": 0.65,
            "free_thresh": 0.196}
    text = yaml.safe_dump(body, sort_keys=False, default_flow_style=None)
    fmt = {".png": "PNG", ".pgm": "PPM"}.get(Path(image_name).suffix.lower())
    if fmt is None:
        raise FloorPlanError(f"floor plan image {image_name!r}: write .pgm or .png")
    _atomic_write(out / image_name, lambda fh: Image.fromarray(trinary_image(plan), mode="L").save(fh, format=fmt))
    _atomic_write(out / yaml_name, lambda fh: fh.write(text.encode()))
    return out / yaml_name


def _atomic_write(path: Path, write) -> None:
    buf = io.BytesIO()
    write(buf)
    atomic_write_bytes(path, buf.getvalue())


def find_nav2_map(directory: str | os.PathLike) -> Path | None:
    """``<directory>/map.yaml`` if it exists (the simulator's and the importer's name), else None."""
    p = Path(directory) / YAML_NAME
    return p if p.is_file() else None


# ---------------------------------------------------------------------- from shapes
def plan_from_boxes(bounds_min: np.ndarray, bounds_max: np.ndarray, occupied_boxes: np.ndarray,
                    resolution: float, *, margin_m: float = 0.0) -> FloorPlan:
    """A plan over ``[bounds_min, bounds_max]`` (x, y; grown by ``margin_m``, outside the
    bounds unknown) where cells whose centre lies inside any of ``occupied_boxes [B, 4]``
    (xmin, ymin, xmax, ymax) are occupied and every other cell inside the bounds is free."""
    lo = np.asarray(bounds_min, dtype=np.float64)[:2] - margin_m
    hi = np.asarray(bounds_max, dtype=np.float64)[:2] + margin_m
    w, h = (int(math.ceil(v)) for v in (hi - lo) / resolution)
    plan = FloorPlan(grid=np.zeros((h, w), np.int8), resolution=resolution, origin=(lo[0], lo[1], 0.0),
                     source={"format": "boxes"})
    x, y = plan.cell_centres()
    grid = np.full((h, w), FREE, dtype=np.int8)
    inner_lo, inner_hi = lo + margin_m, hi - margin_m
    grid[(x < inner_lo[0]) | (x > inner_hi[0]) | (y < inner_lo[1]) | (y > inner_hi[1])] = UNKNOWN
    for b in np.asarray(occupied_boxes, dtype=np.float64).reshape(-1, 4):
        grid[(x >= b[0]) & (x <= b[2]) & (y >= b[1]) & (y <= b[3])] = OCCUPIED
    return FloorPlan(grid=grid, resolution=resolution, origin=plan.origin, source={"format": "boxes"})
