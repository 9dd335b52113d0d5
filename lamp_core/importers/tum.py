"""TUM trajectory + images -> capture.

Trajectory file: one pose per line, ``timestamp tx ty tz qx qy qz qw`` (seconds, metres,
quaternion scalar last; whitespace- or comma-separated), ``#`` comment lines. It is the
pose of *some* sensor frame in the world; the format does not say which axes that frame
has, so the caller must declare them:

- ``axes="opencv"``: the poses are already camera poses with OpenCV axes (camera SLAM:
  ORB-SLAM, DROID-SLAM, the TUM RGB-D ground truth of the optical frame).
- ``axes="rep103"``: the poses are of a REP 103 body (x forward, y left, z up; wheel or
  lidar odometry of a forward-looking camera). The optical frame is appended: rotation
  (x, y, z, w) = (-0.5, 0.5, -0.5, 0.5).

Images: either a directory whose file names are timestamps (``1305031102.175304.png``)
or a list file like TUM RGB-D's ``rgb.txt`` (``timestamp filename`` per line, file names
relative to the list's directory, ``#`` comments). Each image gets the pose interpolated
(position linear, rotation slerp) at its timestamp, provided a trajectory pose lies
within ``max_dt`` seconds of it; other images are skipped and counted (never silently).
"""

from __future__ import annotations

import logging
import math
import os
import re
from pathlib import Path

import numpy as np

from ..capture import Capture, csv_float
from ..errors import CaptureError, ConfigError
from ..geometry import canonicalize_quat
from .common import DEFAULT_ENCODER, IMAGE_EXTENSIONS, CaptureBuilder, body_to_optical, interpolate_poses

log = logging.getLogger(__name__)

TUM_COLUMNS = ["timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
AXES = ("opencv", "rep103")


def _split(line: str) -> list[str]:
    return [p for p in re.split(r"[,\s]+", line.strip()) if p]


def read_tum_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps [K] seconds, increasing, poses [K, 7] xyzw canonical)``.

    Rows in errors are 1-based line numbers of the file.
    """
    p = Path(path)
    fname = str(p)
    if not p.is_file():
        raise CaptureError("trajectory file not found", file=fname)
    try:
        text = p.read_text()
    except UnicodeDecodeError as e:
        raise CaptureError(f"not a text file: {e}", file=fname) from None
    stamps, vals, rows = [], [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = _split(line)
        if len(parts) != 8:
            col = TUM_COLUMNS[len(parts)] if len(parts) < 8 else None
            raise CaptureError(f"{len(parts)} fields, expected 8 ({' '.join(TUM_COLUMNS)}): "
                               f"{'truncated line?' if len(parts) < 8 else 'extra fields'}",
                               file=fname, row=lineno, column=col)
        row = [csv_float(s, fname, lineno, name) for name, s in zip(TUM_COLUMNS, parts)]
        qn = float(np.linalg.norm(row[4:]))
        if qn < 1e-9:
            raise CaptureError("zero quaternion", file=fname, row=lineno, column="qw")
        if abs(qn - 1.0) > 1e-3:
            raise CaptureError(f"quaternion norm {qn:.6f} is not 1 (expected order qx qy qz qw)",
                               file=fname, row=lineno, column="qw")
        stamps.append(row[0])
        vals.append(row[1:])
        rows.append(lineno)
    if not stamps:
        raise CaptureError("no poses (only comments or blank lines)", file=fname)
    t = np.asarray(stamps)
    order = np.argsort(t, kind="stable")
    t, poses, rows_a = t[order], np.asarray(vals)[order], np.asarray(rows)[order]
    dup = np.nonzero(np.diff(t) == 0)[0]
    if len(dup):
        raise CaptureError(f"timestamp {t[dup[0]]!r} appears twice (also on line {rows_a[dup[0]]})",
                           file=fname, row=int(rows_a[dup[0] + 1]), column="timestamp")
    poses[:, 3:] = canonicalize_quat(poses[:, 3:])
    return t, poses


def read_image_list(path: str | os.PathLike) -> list[tuple[float, Path, int]]:
    """``rgb.txt``-style list -> ``[(stamp, image path, line)]``; files must exist."""
    p = Path(path)
    fname = str(p)
    if not p.is_file():
        raise CaptureError("image list not found", file=fname)
    out = []
    for lineno, line in enumerate(p.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise CaptureError(f"{len(parts)} field(s), expected 'timestamp filename'", file=fname,
                               row=lineno, column="filename" if parts else "timestamp")
        t = csv_float(parts[0], fname, lineno, "timestamp")
        img = p.parent / " ".join(parts[1:])
        if not img.is_file():
            raise CaptureError(f"image file {' '.join(parts[1:])!r} not found (looked at {img})", file=fname,
                               row=lineno, column="filename")
        out.append((t, img, lineno))
    if not out:
        raise CaptureError("no images listed", file=fname)
    return out


def scan_image_dir(path: str | os.PathLike) -> list[tuple[float, Path, int]]:
    """Images of a directory whose names are timestamps -> ``[(stamp, path, 0)]``."""
    d = Path(path)
    if not d.is_dir():
        raise CaptureError("image directory not found", file=str(d))
    out = []
    for f in sorted(d.iterdir()):
        if f.suffix.lower() not in IMAGE_EXTENSIONS or not f.is_file():
            continue
        try:
            t = float(f.stem)
        except ValueError:
            raise CaptureError(f"image name {f.name!r} is not a timestamp (seconds, e.g. 1305031102.175304.png); "
                               f"name images by their timestamps or pass an image list (--rgb-list)",
                               file=str(f)) from None
        if not math.isfinite(t):
            raise CaptureError(f"image name {f.name!r} is not a finite timestamp", file=str(f))
        out.append((t, f, 0))
    if not out:
        raise CaptureError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in the directory", file=str(d))
    return out


def associate(traj_t: np.ndarray, img_t: np.ndarray, max_dt: float) -> np.ndarray:
    """Boolean ``[M]``: image ``j`` has a trajectory stamp within ``max_dt`` seconds."""
    idx = np.searchsorted(traj_t, img_t)
    lo = np.clip(idx - 1, 0, len(traj_t) - 1)
    hi = np.clip(idx, 0, len(traj_t) - 1)
    dt = np.minimum(np.abs(img_t - traj_t[lo]), np.abs(img_t - traj_t[hi]))
    return dt <= max_dt + 1e-12


def import_tum(src: str | os.PathLike, out: str | os.PathLike, *, site: str, level: str, axes: str,
               images: str | os.PathLike | None = None, rgb_list: str | os.PathLike | None = None,
               max_dt: float = 0.02, every: int = 1, encoder: str = DEFAULT_ENCODER,
               align: str | os.PathLike | None = None, frame_id: str = "map", elevation: float = 0.0,
               overwrite: bool = False) -> Capture:
    """Import a TUM trajectory ``src`` with images (``images`` dir or ``rgb_list``)."""
    if axes not in AXES:
        raise ConfigError(f"axes = {axes!r}: declare the trajectory's sensor axes, one of {AXES} "
                          f"(opencv: camera poses; rep103: body x forward, z up)", pointer="axes")
    if not (isinstance(max_dt, (int, float)) and math.isfinite(max_dt) and max_dt >= 0):
        raise ConfigError(f"max_dt = {max_dt!r}: must be a finite number >= 0 (seconds)", pointer="max_dt")
    if not isinstance(every, int) or every < 1:
        raise ConfigError(f"every = {every!r}: must be an integer >= 1", pointer="every")
    if (images is None) == (rgb_list is None):
        raise ConfigError("give exactly one of images (a directory of timestamp-named images) and "
                          "rgb_list (a 'timestamp filename' list)", pointer="images")
    traj_t, traj_p = read_tum_trajectory(src)
    listed = read_image_list(rgb_list) if rgb_list is not None else scan_image_dir(images)
    listed.sort(key=lambda r: r[0])
    listed = listed[::every]
    img_t = np.asarray([r[0] for r in listed])
    ok = associate(traj_t, img_t, float(max_dt))
    n_skip = int((~ok).sum())
    if n_skip:
        log.warning("%d of %d images have no trajectory pose within %.3f s and are skipped",
                    n_skip, len(listed), max_dt)
    if not ok.any():
        raise CaptureError(f"none of the {len(listed)} images has a trajectory pose within max_dt = {max_dt} s "
                           f"(images {img_t.min():.6f}..{img_t.max():.6f} s, trajectory {traj_t[0]:.6f}.."
                           f"{traj_t[-1]:.6f} s); check the time base or raise --max-dt", file=str(src))
    keep = [r for r, k in zip(listed, ok) if k]
    t_keep = img_t[ok]
    poses = interpolate_poses(traj_t, traj_p, t_keep)  # [M, 7]
    if axes == "rep103":
        poses = body_to_optical(poses)
    srcs = [Path(src)] + ([Path(rgb_list).parent] if rgb_list is not None else [Path(images)])
    with CaptureBuilder(Path(out), overwrite=overwrite, sources=tuple(srcs)) as b:
        rels = [b.add_image_file(p, p.name) for _, p, _ in keep]
        n = len(rels)
        meta = {"import": {"format": "tum", "source": str(src), "axes": axes, "max_dt": float(max_dt),
                           "n_images_listed": len(listed), "n_images": n,
                           "skipped": {"no_pose_within_max_dt": n_skip} if n_skip else {},
                           "interpolation": "position linear, rotation slerp at the image timestamp"}}
        return b.finish(site=site, level=level, encoder=encoder, poses=poses,
                        ids=[f"{i:06d}" for i in range(n)], images=rels,
                        steps=np.arange(n, dtype=np.int64), stamps=t_keep, frame_id=frame_id,
                        elevation=elevation, meta=meta, align=align)
