"""nerfstudio ``transforms.json`` -> capture.

``frames[i].transform_matrix`` is camera-to-world with OpenGL camera axes (x right, y up,
z back). The OpenCV pose is ``T · diag(1, -1, -1, 1)``: columns 1 and 2 of the rotation
are negated; the position is unchanged.

``applied_transform`` (written by ``ns-process-data``: a 3x4 ``[R | t]`` that took the
COLMAP world to this file's world) is **not** applied by default: the poses stay in the
world of ``transforms.json``, as nerfstudio itself uses them, and the matrix is recorded
in ``capture.json`` (``meta.import.applied_transform``). With
``undo_applied_transform=True`` the poses are mapped back into the original (COLMAP)
world, ``T_colmap = A⁻¹ · T``, e.g. to use alignment points measured in that world.
Either way the scale is arbitrary: align to the map frame with ``align=POINTS.csv``.

Images are ``file_path`` relative to the directory of ``transforms.json``. Frames are
ordered by image name (natural order: ``frame_2`` before ``frame_10``), which for
``ns-process-data`` output is capture order; ``trajectory_step`` follows that order.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..capture import Capture
from ..errors import CaptureError
from ..geometry import matrix_to_quat
from .common import DEFAULT_ENCODER, CaptureBuilder, natural_key

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
ORTHONORMAL_TOLERANCE = 1e-4


def _matrix(value, fname: str, row: int, column: str, shape_ok=((4, 4), (3, 4))) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError("not a numeric matrix", file=fname, row=row, column=column) from None
    if m.shape not in shape_ok:
        raise CaptureError(f"shape {m.shape}, expected one of {list(shape_ok)}", file=fname, row=row,
                           column=column)
    if not np.isfinite(m).all():
        raise CaptureError("non-finite value", file=fname, row=row, column=column)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
        raise CaptureError(f"last row is {m[3].tolist()}, expected [0, 0, 0, 1]", file=fname, row=row,
                           column=column)
    R = m[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ORTHONORMAL_TOLERANCE or np.linalg.det(R) < 0:
        raise CaptureError(f"rotation part is not a rotation (|RᵀR - I| = {err:.2e}, det = "
                           f"{np.linalg.det(R):.4f}); a camera-to-world matrix must be rigid",
                           file=fname, row=row, column=column)
    return m


def read_nerfstudio(src: str | os.PathLike, *, undo_applied_transform: bool = False) -> dict:
    """Parse ``transforms.json`` (or a directory holding it) without touching images.

    Returns ``{"path", "root", "poses" [N, 7] (OpenCV T_world_camera), "files" [N] (as in
    the file), "image_paths" [N] (absolute), "applied_transform" | None}`` in frame order
    (natural order of ``file_path``). Row numbers in errors are frame indices (0-based, as
    in ``frames[i]``).
    """
    p = Path(src)
    if p.is_dir():
        p = p / "transforms.json"
    fname = str(p)
    if not p.is_file():
        raise CaptureError("transforms.json not found", file=fname)
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise CaptureError(f"invalid JSON (truncated?): {e}", file=fname) from None
    except UnicodeDecodeError as e:
        raise CaptureError(f"not a text file: {e}", file=fname) from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise CaptureError("expected an object with a 'frames' list", file=fname, column="frames")
    if not data["frames"]:
        raise CaptureError("'frames' is empty", file=fname, column="frames")
    applied = None
    if "applied_transform" in data:
        applied = _matrix(data["applied_transform"], fname, None, "applied_transform")
    root = p.parent
    recs = []
    for i, fr in enumerate(data["frames"]):
        if not isinstance(fr, dict):
            raise CaptureError("frame is not an object", file=fname, row=i, column="frames")
        if "file_path" not in fr or not isinstance(fr["file_path"], str) or not fr["file_path"].strip():
            raise CaptureError("missing or empty 'file_path'", file=fname, row=i, column="file_path")
        if "transform_matrix" not in fr:
            raise CaptureError("missing 'transform_matrix'", file=fname, row=i, column="transform_matrix")
        T = _matrix(fr["transform_matrix"], fname, i, "transform_matrix")
        if applied is not None and undo_applied_transform:
            T = np.linalg.inv(applied) @ T
        T_cv = T @ OPENGL_TO_OPENCV  # OpenGL camera axes -> OpenCV
        img = (root / fr["file_path"]).resolve()
        if not img.is_file() and img.suffix == "":
            for ext in (".png", ".jpg", ".jpeg"):  # nerfstudio tolerates a missing extension
                if img.with_suffix(ext).is_file():
                    img = img.with_suffix(ext)
                    break
        if not img.is_file():
            raise CaptureError(f"image file {fr['file_path']!r} not found (looked at {img})", file=fname,
                               row=i, column="file_path")
        pose = np.concatenate([T_cv[:3, 3], matrix_to_quat(T_cv[:3, :3])])
        recs.append((fr["file_path"], img, pose))
    recs.sort(key=lambda r: natural_key(r[0]))
    return {"path": p, "root": root, "poses": np.stack([r[2] for r in recs]),
            "files": [r[0] for r in recs], "image_paths": [r[1] for r in recs],
            "applied_transform": applied}


def import_nerfstudio(src: str | os.PathLike, out: str | os.PathLike, *, site: str, level: str,
                      encoder: str = DEFAULT_ENCODER, undo_applied_transform: bool = False,
                      align: str | os.PathLike | None = None, frame_id: str = "map",
                      elevation: float = 0.0, overwrite: bool = False) -> Capture:
    """Import a nerfstudio dataset (``transforms.json`` or its directory) into capture ``out``."""
    d = read_nerfstudio(src, undo_applied_transform=undo_applied_transform)
    with CaptureBuilder(Path(out), overwrite=overwrite, sources=(d["root"],)) as b:
        images = []
        for f, img in zip(d["files"], d["image_paths"]):
            rel = Path(f)
            hint = str(Path(*rel.parts[1:])) if len(rel.parts) > 1 and rel.parts[0] == "images" else f
            images.append(b.add_image_file(img, hint))
        n = len(images)
        meta = {"import": {
            "format": "nerfstudio", "source": str(d["path"]), "n_frames": n, "skipped": {},
            "conversion": "transform_matrix (camera->world, OpenGL axes) · diag(1,-1,-1,1)",
            "applied_transform": None if d["applied_transform"] is None else d["applied_transform"][:3].tolist(),
            "applied_transform_undone": bool(undo_applied_transform and d["applied_transform"] is not None),
        }}
        return b.finish(site=site, level=level, encoder=encoder, poses=d["poses"],
                        ids=[f"{i:06d}" for i in range(n)], images=images,
                        steps=np.arange(n, dtype=np.int64), frame_id=frame_id, elevation=elevation,
                        meta=meta, align=align)
