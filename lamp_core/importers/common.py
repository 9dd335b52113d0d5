"""Shared parts of the importers: staging and writing a capture, pose interpolation,
REP 103 body -> optical axes, image naming."""

from __future__ import annotations

import logging
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..capture import Capture, read_capture, write_capture
from ..errors import CaptureError
from ..fsio import staging_dir
from ..geometry import canonicalize_poses, canonicalize_quat

log = logging.getLogger(__name__)

DEFAULT_ENCODER = "open_clip:ViT-B-32:laion2b_s34b_b79k"
"""Encoder recorded in imported captures unless another is named (real images -> open_clip)."""

Q_BODY_OPTICAL = np.array([-0.5, 0.5, -0.5, 0.5])
"""Rotation (xyzw) of a REP 103 optical frame (z forward, x right, y down) in its REP 103
body frame (x forward, y left, z up): append it to a body pose to get the camera pose."""

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def natural_key(s: str) -> list:
    """Sort key treating digit runs as numbers (``frame_2`` before ``frame_10``)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(s))]


def body_to_optical(poses: np.ndarray) -> np.ndarray:
    """``[N, 7]`` poses of REP 103 body frames -> poses of their optical frames."""
    poses = np.asarray(poses, dtype=np.float64)
    r = Rotation.from_quat(poses[:, 3:]) * Rotation.from_quat(Q_BODY_OPTICAL)
    out = poses.copy()
    out[:, 3:] = canonicalize_quat(r.as_quat())
    return out


def parse_pose7(text: str, what: str) -> np.ndarray:
    """``"x,y,z,qx,qy,qz,qw"`` -> ``[7]`` (unit quaternion) or a CaptureError naming ``what``."""
    parts = [p for p in re.split(r"[,\s]+", str(text).strip()) if p]
    if len(parts) != 7:
        raise CaptureError(f"{what} must be 7 numbers x,y,z,qx,qy,qz,qw (quaternion scalar last), "
                           f"got {text!r}")
    try:
        v = np.array([float(p) for p in parts])
    except ValueError:
        raise CaptureError(f"{what}: not numbers: {text!r}") from None
    if not np.isfinite(v).all():
        raise CaptureError(f"{what}: non-finite value in {text!r}")
    n = np.linalg.norm(v[3:])
    if abs(n - 1.0) > 1e-3:
        raise CaptureError(f"{what}: quaternion norm is {n:.6f}, not 1 (order is qx,qy,qz,qw)")
    v[3:] = canonicalize_quat(v[3:])
    return v


def interpolate_poses(times: np.ndarray, poses: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses at ``t`` ``[M]`` from samples ``(times [K] increasing, poses [K, 7])``:
    position linear, rotation slerp. ``t`` must lie in ``[times[0], times[-1]]``."""
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if len(t) == 0:
        return np.zeros((0, 7))
    if len(times) == 1:
        return np.repeat(poses[:1], len(t), axis=0)
    tc = np.clip(t, times[0], times[-1])
    pos = np.stack([np.interp(tc, times, poses[:, k]) for k in range(3)], axis=1)  # [M, 3]
    rot = Slerp(times, Rotation.from_quat(poses[:, 3:]))(tc)
    return np.concatenate([pos, canonicalize_quat(rot.as_quat())], axis=1)


def safe_rel(name: str) -> PurePosixPath:
    """A relative POSIX path that stays inside its directory (``..`` and roots removed)."""
    parts = [p for p in PurePosixPath(str(name).replace("\\", "/")).parts
             if p not in ("", ".", "..", "/")]
    parts = [re.sub(r"[^A-Za-z0-9._+=@-]", "_", p) for p in parts]
    return PurePosixPath(*parts) if parts else PurePosixPath("image")


@dataclass
class CaptureBuilder:
    """Stages images next to ``out`` and writes the capture atomically.

    Use as a context manager; the staging directory is removed on exit.
    """

    out: Path
    overwrite: bool = False
    sources: tuple = ()
    """Input paths that ``out`` must not replace (an import never overwrites its source)."""
    _rels: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        out_r = self.out.resolve()
        for s in self.sources:
            s_r = Path(s).resolve()
            if out_r == s_r or out_r in s_r.parents:
                raise CaptureError(f"output directory {self.out} would replace the input {s}; "
                                   f"choose another --out", file=str(self.out))
        if self.out.exists() and not self.overwrite:
            if not self.out.is_dir() or any(self.out.iterdir()):
                raise CaptureError(f"output {self.out} already exists; pass --overwrite to replace it",
                                   file=str(self.out))
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._stage = staging_dir(self.out)  # locked while in use; removed on exit
        self.staging = self._stage.__enter__()

    def __enter__(self) -> "CaptureBuilder":
        return self

    def __exit__(self, *exc) -> None:
        self._stage.__exit__(*exc)

    def _unique(self, hint: str, key: Any) -> tuple[str, bool]:
        rel = PurePosixPath("images") / safe_rel(hint)
        base, k = rel, 1
        while str(rel) in self._rels and self._rels[str(rel)] != key:
            rel = base.with_name(f"{base.stem}_{k}{base.suffix}")
            k += 1
        existed = str(rel) in self._rels
        self._rels[str(rel)] = key
        return str(rel), existed

    def add_image_file(self, src: Path, hint: str | None = None) -> str:
        """Copy (or hard-link) ``src`` into the staged ``images/``; returns its relative path."""
        src = Path(src)
        rel, existed = self._unique(hint or src.name, ("file", str(src.resolve())))
        if not existed:
            dst = self.staging / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src, dst)
            except OSError:
                shutil.copy2(src, dst)
        return rel

    def add_image_bytes(self, data: bytes, hint: str) -> str:
        rel, _ = self._unique(hint, ("bytes", len(self._rels)))
        dst = self.staging / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(data)
        return rel

    def add_image_pil(self, img, hint: str) -> str:
        rel, _ = self._unique(hint, ("pil", len(self._rels)))
        dst = self.staging / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        img.save(dst)
        return rel

    def finish(self, *, site: str, level: str, encoder: str, poses: np.ndarray, ids: list[str],
               images: list[str], steps: np.ndarray | None = None, stamps: np.ndarray | None = None,
               frame_id: str = "map", elevation: float = 0.0, meta: dict[str, Any] | None = None,
               align: str | os.PathLike | None = None) -> Capture:
        """Align (optional), validate, write to ``out`` and return the capture as read back."""
        from .align import align_poses

        for name, v in (("site", site), ("level", level), ("encoder", encoder), ("frame_id", frame_id)):
            if not isinstance(v, str) or not v.strip():
                raise CaptureError(f"{name} must be a non-empty string, got {v!r}", column=name)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 7)
        if len(poses) == 0:
            raise CaptureError("no poses to import", file=str(self.out))
        bad = ~np.isfinite(poses).all(axis=1)
        if bad.any():
            raise CaptureError(f"non-finite pose for image {images[int(np.argmax(bad))]!r}")
        poses = canonicalize_poses(poses)
        meta = dict(meta or {})
        if align is not None:
            poses, res = align_poses(poses, align)
            meta["alignment"] = res.to_dict()
            log.info("aligned with %s: scale %.6g, RMS residual %.4g m over %d points", align,
                     res.scale, res.rms_residual_m, res.n_points)
        cap = Capture(site=site, level=level, encoder=encoder, poses=poses, ids=list(ids),
                      images=list(images), trajectory_step=None if steps is None else np.asarray(steps, np.int64),
                      stamp=None if stamps is None else np.asarray(stamps, np.float64),
                      frame_id=frame_id, elevation=float(elevation), meta=meta, root=self.staging)
        write_capture(cap, self.out)
        return read_capture(self.out)
