"""The ``lamp-capture/1`` format: the input of a map build.

A directory holding::

    capture.json    {"format": "lamp-capture/1", "site", "level", "frame_id", "encoder",
                     "embedding_dim", optional "elevation", "simulated", ...}
    poses.csv       id,tx,ty,tz,qx,qy,qz,qw[,image][,trajectory_step][,stamp]
    embeddings.npy  float32 [N, d], row i <-> poses.csv row i (optional with images)
    images/         optional; poses.csv paths are relative to the capture directory

Every validation error names the file, the row (1-based data row; the header is row 0)
and the column.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import CaptureError
from .fsio import replace_dir, staging_dir
from .geometry import canonicalize_quat

FORMAT = "lamp-capture/1"
POSE_COLUMNS = ["id", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
OPTIONAL_COLUMNS = ["image", "trajectory_step", "stamp"]
QUAT_NORM_TOLERANCE = 1e-3
"""A quaternion whose norm is within this of 1 is renormalised; farther off is rejected."""


@dataclass
class Capture:
    """An in-memory capture. ``poses`` is ``[N, 7]`` T_world_camera (xyzw, canonical)."""

    site: str
    level: str
    encoder: str
    poses: np.ndarray
    ids: list[str]
    embeddings: np.ndarray | None = None  # [N, d] float32, unit rows
    images: list[str] | None = None  # relative paths, or None
    trajectory_step: np.ndarray | None = None  # [N] int64
    stamp: np.ndarray | None = None  # [N] float64 seconds
    frame_id: str = "map"
    embedding_dim: int | None = None
    elevation: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)
    root: Path | None = None
    """Directory the capture was read from (images resolve against it)."""

    def __post_init__(self) -> None:
        n = len(self.poses)
        if self.embedding_dim is None and self.embeddings is not None:
            self.embedding_dim = int(self.embeddings.shape[1])
        if len(self.ids) != n:
            raise CaptureError(f"{len(self.ids)} ids for {n} poses", file="poses.csv")
        if self.embeddings is not None and len(self.embeddings) != n:
            raise CaptureError(f"{len(self.embeddings)} embedding rows for {n} poses",
                               file="embeddings.npy")

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def steps(self) -> np.ndarray:
        """Trajectory step of each pose (row order when the capture has none)."""
        if self.trajectory_step is not None:
            return self.trajectory_step
        return np.arange(len(self.poses), dtype=np.int64)

    def image_path(self, i: int) -> Path:
        if self.images is None or self.root is None:
            raise CaptureError("capture has no images", file="poses.csv", row=i + 1, column="image")
        return self.root / self.images[i]


def csv_float(value: str, file: str, row: int, column: str) -> float:
    """The number in one field of a text table (``poses.csv``, a points CSV, a TUM or COLMAP
    text file); CaptureError names the file, row and column when it is not a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CaptureError(f"not a number: {value!r}", file=file, row=row, column=column) from None
    if not math.isfinite(v):
        raise CaptureError(f"non-finite value {value!r}", file=file, row=row, column=column)
    return v


def read_capture(path: str | os.PathLike, *, require_embeddings: bool = False) -> Capture:
    """Read and validate a capture directory."""
    root = Path(path)
    if not root.is_dir():
        raise CaptureError("capture directory does not exist", file=str(root))
    meta_path = root / "capture.json"
    if not meta_path.is_file():
        raise CaptureError("missing capture.json", file=str(meta_path))
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise CaptureError(f"invalid JSON: {e}", file=str(meta_path)) from None
    if not isinstance(meta, dict):
        raise CaptureError("top level must be an object", file=str(meta_path))
    if meta.get("format") != FORMAT:
        raise CaptureError(f"format is {meta.get('format')!r}, expected {FORMAT!r}",
                           file=str(meta_path), column="format")
    for key in ("site", "level", "encoder"):
        if not isinstance(meta.get(key), str) or not meta[key]:
            raise CaptureError(f"missing or empty string field {key!r}", file=str(meta_path), column=key)
    dim = meta.get("embedding_dim")
    if dim is not None and (not isinstance(dim, int) or dim <= 0):
        raise CaptureError(f"embedding_dim must be a positive integer, got {dim!r}",
                           file=str(meta_path), column="embedding_dim")

    csv_path = root / "poses.csv"
    if not csv_path.is_file():
        raise CaptureError("missing poses.csv", file=str(csv_path))
    fname = str(csv_path)
    with open(csv_path, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise CaptureError("empty file (no header)", file=fname, row=0) from None
        missing = [c for c in POSE_COLUMNS if c not in header]
        if missing:
            raise CaptureError(f"header lacks column(s) {missing}; got {header}", file=fname, row=0)
        unknown = [c for c in header if c not in POSE_COLUMNS + OPTIONAL_COLUMNS]
        if unknown:
            raise CaptureError(f"unknown column(s) {unknown}", file=fname, row=0)
        col = {c: header.index(c) for c in header}
        ids: list[str] = []
        vals: list[list[float]] = []
        images: list[str] = []
        steps: list[int] = []
        stamps: list[float] = []
        seen: set[str] = set()
        for r, line in enumerate(reader, start=1):
            if not line or all(not x.strip() for x in line):
                continue
            if len(line) != len(header):
                raise CaptureError(f"{len(line)} fields, header has {len(header)}", file=fname, row=r)
            pid = line[col["id"]].strip()
            if not pid:
                raise CaptureError("empty id", file=fname, row=r, column="id")
            if pid in seen:
                raise CaptureError(f"duplicate id {pid!r}", file=fname, row=r, column="id")
            seen.add(pid)
            ids.append(pid)
            row_vals = [csv_float(line[col[c]], fname, r, c) for c in POSE_COLUMNS[1:]]
            q = np.array(row_vals[3:])
            qn = float(np.linalg.norm(q))
            if qn < 1e-9:
                raise CaptureError("zero quaternion", file=fname, row=r, column="qw")
            if abs(qn - 1.0) > QUAT_NORM_TOLERANCE:
                raise CaptureError(f"quaternion norm {qn:.6f} is not 1 (tolerance {QUAT_NORM_TOLERANCE})",
                                   file=fname, row=r, column="qw")
            vals.append(row_vals)
            if "image" in col:
                img = line[col["image"]].strip()
                if not img:
                    raise CaptureError("empty image path", file=fname, row=r, column="image")
                p = (root / img).resolve()
                if not p.is_relative_to(root.resolve()):
                    raise CaptureError(f"image path {img!r} leaves the capture directory",
                                       file=fname, row=r, column="image")
                if not p.is_file():
                    raise CaptureError(f"image file {img!r} not found", file=fname, row=r, column="image")
                images.append(img)
            if "trajectory_step" in col:
                s = line[col["trajectory_step"]].strip()
                try:
                    steps.append(int(s))
                except ValueError:
                    raise CaptureError(f"not an integer: {s!r}", file=fname, row=r,
                                       column="trajectory_step") from None
            if "stamp" in col:
                stamps.append(csv_float(line[col["stamp"]], fname, r, "stamp"))
    if not ids:
        raise CaptureError("no pose rows", file=fname, row=1)
    arr = np.asarray(vals, dtype=np.float64)
    arr[:, 3:] = canonicalize_quat(arr[:, 3:])

    emb = None
    emb_path = root / "embeddings.npy"
    if emb_path.is_file():
        try:
            emb = np.load(emb_path, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any unreadable file is a capture error
            raise CaptureError(f"cannot read: {e}", file=str(emb_path)) from None
        if emb.ndim != 2:
            raise CaptureError(f"expected a 2-D array, got shape {emb.shape}", file=str(emb_path))
        if len(emb) != len(ids):
            raise CaptureError(f"{len(emb)} rows but poses.csv has {len(ids)}", file=str(emb_path))
        if dim is not None and emb.shape[1] != dim:
            raise CaptureError(f"dimension {emb.shape[1]} but capture.json says embedding_dim {dim}",
                               file=str(emb_path), column="embedding_dim")
        emb = emb.astype(np.float32, copy=False)
        bad = ~np.isfinite(emb).all(axis=1)
        if bad.any():
            r = int(np.argmax(bad))
            c = int(np.argmax(~np.isfinite(emb[r])))
            raise CaptureError("non-finite value", file=str(emb_path), row=r + 1, column=str(c))
        n = np.linalg.norm(emb, axis=1)
        if (n < 1e-8).any():
            r = int(np.argmax(n < 1e-8))
            raise CaptureError("zero embedding vector", file=str(emb_path), row=r + 1)
        emb = (emb / n[:, None]).astype(np.float32)
    elif require_embeddings or not images:
        raise CaptureError("missing embeddings.npy (and no images to compute them from)", file=str(emb_path))

    extra = {k: v for k, v in meta.items()
             if k not in ("format", "site", "level", "encoder", "embedding_dim", "frame_id", "elevation")}
    return Capture(
        site=meta["site"], level=meta["level"], encoder=meta["encoder"], poses=arr, ids=ids,
        embeddings=emb, images=images or None,
        trajectory_step=np.asarray(steps, dtype=np.int64) if steps else None,
        stamp=np.asarray(stamps, dtype=np.float64) if stamps else None,
        frame_id=str(meta.get("frame_id", "map")),
        embedding_dim=dim if dim is not None else (int(emb.shape[1]) if emb is not None else None),
        elevation=float(meta.get("elevation", 0.0)), meta=extra, root=root,
    )


def write_capture(cap: Capture, path: str | os.PathLike, *, copy_images_from: Path | None = None) -> Path:
    """Write ``cap`` atomically to directory ``path`` (replaced if present).

    Images, if any, are copied from ``copy_images_from`` (default ``cap.root``) unless the
    capture is being written in place.
    """
    out = Path(path)
    with staging_dir(out) as tmp:
        meta = {"format": FORMAT, "site": cap.site, "level": cap.level, "frame_id": cap.frame_id,
                "encoder": cap.encoder,
                "embedding_dim": int(cap.embedding_dim) if cap.embedding_dim else
                (int(cap.embeddings.shape[1]) if cap.embeddings is not None else None),
                "elevation": float(cap.elevation), **cap.meta}
        (tmp / "capture.json").write_text(json.dumps(meta, indent=2))
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        header = list(POSE_COLUMNS)
        if cap.images is not None:
            header.append("image")
        if cap.trajectory_step is not None:
            header.append("trajectory_step")
        if cap.stamp is not None:
            header.append("stamp")
        w.writerow(header)
        for i, pid in enumerate(cap.ids):
            row: list[Any] = [pid] + [repr(float(x)) for x in cap.poses[i]]
            if cap.images is not None:
                row.append(cap.images[i])
            if cap.trajectory_step is not None:
                row.append(int(cap.trajectory_step[i]))
            if cap.stamp is not None:
                row.append(repr(float(cap.stamp[i])))
            w.writerow(row)
        (tmp / "poses.csv").write_text(buf.getvalue())
        if cap.embeddings is not None:
            np.save(tmp / "embeddings.npy", np.asarray(cap.embeddings, dtype=np.float32))
        src_root = copy_images_from or cap.root
        if cap.images is not None and src_root is not None:
            for rel in cap.images:
                src = Path(src_root) / rel
                dst = tmp / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                if src.is_file():
                    shutil.copy2(src, dst)
        replace_dir(tmp, out)
    return out


