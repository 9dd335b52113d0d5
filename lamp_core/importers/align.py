"""Similarity alignment of an imported capture to the fleet's map frame.

SfM and SLAM worlds (COLMAP, nerfstudio, visual odometry) have an arbitrary origin,
orientation and — for monocular methods — scale. Given >= 3 point correspondences
``src`` (in the imported world) -> ``dst`` (in the site's map frame, z up, metres), the
similarity ``x -> s·R·x + t`` is estimated with Umeyama's method and applied to every
camera pose (positions scaled, rotated and shifted; orientations rotated).

Points file: CSV with header ``src_x,src_y,src_z,dst_x,dst_y,dst_z`` (extra columns such
as ``name`` are ignored), one correspondence per row, ``#`` lines ignored.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..capture import csv_float
from ..errors import CaptureError, LampError
from ..geometry import apply_similarity, umeyama

POINT_COLUMNS = ("src_x", "src_y", "src_z", "dst_x", "dst_y", "dst_z")


@dataclass(frozen=True)
class AlignmentResult:
    """A fitted similarity ``dst ≈ scale·R·src + t`` and how well it fits."""

    scale: float
    """Scale factor s (1 = the imported world is already metric)."""
    rotation: np.ndarray
    """R ``[3, 3]``."""
    translation: np.ndarray
    """t ``[3]`` (metres, map frame)."""
    rms_residual_m: float
    """Root-mean-square distance between ``s·R·src + t`` and ``dst`` over the points (m)."""
    max_residual_m: float
    """Largest such distance (m)."""
    n_points: int
    """Number of correspondences."""
    source: str = ""
    """The points file."""

    def apply_points(self, p: np.ndarray) -> np.ndarray:
        """``[K, 3]`` -> ``[K, 3]``."""
        return self.scale * np.asarray(p, dtype=np.float64) @ self.rotation.T + self.translation

    def to_dict(self) -> dict[str, Any]:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(),
                "translation": self.translation.tolist(), "rms_residual_m": float(self.rms_residual_m),
                "max_residual_m": float(self.max_residual_m), "n_points": int(self.n_points),
                "source": self.source}


def read_alignment_points(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a points CSV -> ``(src [K, 3], dst [K, 3])``; CaptureError names file/row/column."""
    p = Path(path)
    fname = str(p)
    if not p.is_file():
        raise CaptureError("alignment points file not found", file=fname)
    with open(p, newline="") as fh:
        lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    reader = csv.reader(lines)
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise CaptureError("empty file (no header)", file=fname, row=0) from None
    missing = [c for c in POINT_COLUMNS if c not in header]
    if missing:
        raise CaptureError(f"header lacks column(s) {missing}; expected {list(POINT_COLUMNS)}, got {header}",
                           file=fname, row=0)
    col = {c: header.index(c) for c in POINT_COLUMNS}
    rows = []
    for r, line in enumerate(reader, start=1):
        if len(line) != len(header):
            raise CaptureError(f"{len(line)} fields, header has {len(header)}", file=fname, row=r)
        rows.append([csv_float(line[col[c]].strip(), fname, r, c) for c in POINT_COLUMNS])
    if len(rows) < 3:
        raise CaptureError(f"alignment needs at least 3 point pairs, got {len(rows)}", file=fname)
    a = np.asarray(rows, dtype=np.float64)
    return a[:, :3], a[:, 3:]


def fit_alignment(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True,
                  source: str = "") -> AlignmentResult:
    """Umeyama fit with residuals. Raises CaptureError on degenerate (collinear) points."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    xs = src - src.mean(0)
    sv = np.linalg.svd(xs, compute_uv=False)
    if len(sv) < 2 or sv[1] < 1e-9 * max(sv[0], 1e-12):
        raise CaptureError("alignment points are collinear (or coincide): the rotation about their line "
                           "is undetermined; add a point off that line", file=source or None)
    try:
        s, R, t = umeyama(src, dst, with_scale=with_scale)
    except LampError as e:
        raise CaptureError(str(e), file=source or None) from None
    res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
    return AlignmentResult(scale=float(s), rotation=R, translation=t,
                           rms_residual_m=float(np.sqrt(np.mean(res ** 2))),
                           max_residual_m=float(res.max()), n_points=len(src), source=source)


def align_poses(poses: np.ndarray, points: str | os.PathLike | tuple[np.ndarray, np.ndarray], *,
                with_scale: bool = True) -> tuple[np.ndarray, AlignmentResult]:
    """Fit the similarity from ``points`` (a CSV path or ``(src, dst)``) and apply it to
    ``poses [N, 7]`` (T_world_camera). Returns ``(aligned poses [N, 7], result)``."""
    if isinstance(points, (str, os.PathLike)):
        src, dst = read_alignment_points(points)
        source = str(points)
    else:
        src, dst = points
        source = ""
    res = fit_alignment(src, dst, with_scale=with_scale, source=source)
    return apply_similarity(poses, res.scale, res.rotation, res.translation), res
