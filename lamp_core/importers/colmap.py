"""COLMAP sparse model (text or binary) -> capture.

COLMAP stores ``cam_from_world`` (world -> camera) with a scalar-first quaternion
``QW QX QY QZ`` and translation ``TX TY TZ``, OpenCV camera axes. The camera pose is
``R_wc = R_cwᵀ``, ``t_wc = -R_cwᵀ · t_cw``.

Reading: the binary model (``images.bin`` ...) and the text model (``images.txt`` ...)
are read with ``pycolmap.Reconstruction`` (which also understands rigs and frames of
COLMAP >= 3.12). Because pycolmap neither names the offending line nor notices every
truncated file, ``images.bin`` / ``cameras.bin`` are also walked record by record against
COLMAP's documented layout, and ``images.txt`` is also parsed by a careful line parser;
errors name file, record/line and field. When pycolmap cannot read a model that is
otherwise sound (e.g. ``points3D`` missing or damaged: it is not needed here), the
walked/parsed records are used.

The world of a COLMAP model has arbitrary origin, orientation and scale: pass
``align=POINTS.csv`` to bring it into the site's map frame.

Images: ``NAME`` relative to ``image_dir`` (default: the first of ``<model>/images``,
``<model>/../images``, ``<model>/../../images`` that exists — COLMAP's
``project/images`` + ``project/sparse/0`` layout). Ordering is by image name (natural
order), which is capture order for sequentially named frames; images of one COLMAP
frame (a rig snapshot) share a ``trajectory_step``.
"""

from __future__ import annotations

import logging
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..capture import Capture, csv_float
from ..errors import CaptureError
from ..geometry import canonicalize_quat
from .common import DEFAULT_ENCODER, CaptureBuilder, natural_key

log = logging.getLogger(__name__)

# Number of intrinsic parameters per COLMAP camera model id (src/colmap/sensor/models.h).
CAMERA_MODEL_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16,
                       12: 4, 13: 5, 14: 3, 15: 4, 16: 6, 17: 4}


@dataclass
class ColmapImage:
    image_id: int
    name: str
    camera_id: int
    qvec_wxyz: np.ndarray  # [4] cam_from_world rotation, scalar first
    tvec: np.ndarray  # [3] cam_from_world translation
    frame_id: int | None = None
    source: str = ""
    where: dict = field(default_factory=dict)  # file / row for error messages


@dataclass
class ColmapModel:
    path: Path
    kind: str  # "text" | "binary"
    reader: str  # "pycolmap" | "lamp"
    images: list[ColmapImage]
    n_unposed: int = 0

    def poses(self) -> np.ndarray:
        """``[N, 7]`` T_world_camera (xyzw) of ``images``, in their order."""
        out = np.zeros((len(self.images), 7))
        for i, im in enumerate(self.images):
            q = im.qvec_wxyz
            R_cw = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
            R_wc = R_cw.T
            out[i, :3] = -R_wc @ im.tvec
            out[i, 3:] = canonicalize_quat(Rotation.from_matrix(R_wc).as_quat())
        return out


# -- binary ---------------------------------------------------------------------------------


class _Buf:
    def __init__(self, data: bytes, fname: str, what: str):
        self.d, self.off, self.fname, self.what = data, 0, fname, what

    def take(self, fmt: str, rec: int | None, fieldname: str):
        size = struct.calcsize(fmt)
        if self.off + size > len(self.d):
            raise CaptureError(f"file ends inside {self.what} record {rec} (field {fieldname}, byte {self.off} "
                               f"of {len(self.d)}): truncated?", file=self.fname, row=rec, column=fieldname)
        v = struct.unpack_from(fmt, self.d, self.off)
        self.off += size
        return v

    def cstring(self, rec: int, fieldname: str) -> str:
        end = self.d.find(b"\0", self.off)
        if end < 0:
            raise CaptureError(f"file ends inside the name of {self.what} record {rec}: truncated?",
                               file=self.fname, row=rec, column=fieldname)
        s = self.d[self.off:end]
        self.off = end + 1
        try:
            return s.decode("utf-8")
        except UnicodeDecodeError:
            raise CaptureError("image name is not UTF-8 (corrupt file?)", file=self.fname, row=rec,
                               column=fieldname) from None


def walk_images_bin(path: Path) -> list[ColmapImage]:
    """Parse ``images.bin`` per COLMAP's layout, checking every byte is accounted for.

    Layout (little endian): ``uint64 num_images``; per image ``uint32 image_id``,
    ``double qw, qx, qy, qz``, ``double tx, ty, tz``, ``uint32 camera_id``, NUL-terminated
    name, ``uint64 num_points2D``, then ``num_points2D × (double x, double y, uint64
    point3D_id)``. Rows in errors are 0-based record indices.
    """
    fname = str(path)
    b = _Buf(path.read_bytes(), fname, "image")
    (n,) = b.take("<Q", None, "num_images")
    if n > len(b.d):
        raise CaptureError(f"num_images = {n} is larger than the file: not an images.bin?", file=fname,
                           column="num_images")
    out = []
    for r in range(n):
        (iid,) = b.take("<I", r, "image_id")
        q = np.array(b.take("<4d", r, "qvec"))
        t = np.array(b.take("<3d", r, "tvec"))
        (cid,) = b.take("<I", r, "camera_id")
        name = b.cstring(r, "name")
        (npts,) = b.take("<Q", r, "num_points2D")
        size = npts * 24
        if b.off + size > len(b.d):
            raise CaptureError(f"file ends inside the 2-D points of image record {r} ({name!r}): truncated?",
                               file=fname, row=r, column="points2D")
        b.off += size
        out.append(ColmapImage(iid, name, cid, q, t, source=fname, where={"file": fname, "row": r}))
    if b.off != len(b.d):
        raise CaptureError(f"{len(b.d) - b.off} unexpected bytes after the last of {n} image records",
                           file=fname)
    return out


def walk_cameras_bin(path: Path) -> set[int]:
    """Check ``cameras.bin`` (``uint64 num``; per camera ``uint32 id, int32 model, uint64 w, h,
    double params[k]``) and return the camera ids."""
    fname = str(path)
    b = _Buf(path.read_bytes(), fname, "camera")
    (n,) = b.take("<Q", None, "num_cameras")
    if n > len(b.d):
        raise CaptureError(f"num_cameras = {n} is larger than the file: not a cameras.bin?", file=fname)
    ids = set()
    for r in range(n):
        cid, model = b.take("<Ii", r, "camera_id/model_id")
        if model not in CAMERA_MODEL_PARAMS:
            raise CaptureError(f"unknown camera model id {model}", file=fname, row=r, column="model_id")
        b.take("<QQ", r, "width/height")
        b.take(f"<{CAMERA_MODEL_PARAMS[model]}d", r, "params")
        ids.add(cid)
    if b.off != len(b.d):
        raise CaptureError(f"{len(b.d) - b.off} unexpected bytes after the last of {n} camera records",
                           file=fname)
    return ids


# -- text -----------------------------------------------------------------------------------

_IMAGE_FIELDS = ["IMAGE_ID", "QW", "QX", "QY", "QZ", "TX", "TY", "TZ", "CAMERA_ID", "NAME"]


def parse_images_txt(path: Path) -> list[ColmapImage]:
    """Careful parser of ``images.txt``: two lines per image (pose line, then the 2-D points
    line, possibly empty); ``#`` comments. Rows in errors are 1-based line numbers."""
    fname = str(path)
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as e:
        raise CaptureError(f"not a text file: {e}", file=fname) from None
    out: list[ColmapImage] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if not line.strip() or line.lstrip().startswith("#"):
            i += 1
            continue
        lineno = i + 1
        parts = line.split()
        if len(parts) < len(_IMAGE_FIELDS):
            col = _IMAGE_FIELDS[len(parts)] if len(parts) < len(_IMAGE_FIELDS) else None
            raise CaptureError(f"{len(parts)} fields, expected {len(_IMAGE_FIELDS)} "
                               f"({' '.join(_IMAGE_FIELDS)}): truncated line?", file=fname, row=lineno,
                               column=col)
        vals = []
        for k, name in enumerate(_IMAGE_FIELDS[:9]):
            s = parts[k]
            if name not in ("IMAGE_ID", "CAMERA_ID"):
                vals.append(csv_float(s, fname, lineno, name))
                continue
            try:
                vals.append(int(s))
            except ValueError:
                raise CaptureError(f"not an integer: {s!r}", file=fname, row=lineno, column=name) from None
        name = " ".join(parts[9:])  # names may contain spaces
        out.append(ColmapImage(vals[0], name, vals[8], np.array(vals[1:5], dtype=np.float64),
                               np.array(vals[5:8], dtype=np.float64), source=fname,
                               where={"file": fname, "row": lineno}))
        # The next line holds the 2-D points (may be empty); a comment line cannot sit between.
        if i + 1 < len(lines):
            pts = lines[i + 1].split()
            if pts and len(pts) % 3 != 0:
                raise CaptureError(f"{len(pts)} values in the POINTS2D line, expected triples (X, Y, "
                                   f"POINT3D_ID)", file=fname, row=i + 2, column="POINTS2D")
        i += 2
    return out


# -- model ----------------------------------------------------------------------------------


def _find_model_dir(src: Path) -> Path:
    if src.is_file():
        src = src.parent
    if not src.is_dir():
        raise CaptureError("COLMAP model directory not found", file=str(src))
    for cand in (src, src / "sparse" / "0", src / "sparse", src / "0"):
        if (cand / "images.bin").is_file() or (cand / "images.txt").is_file():
            return cand
    raise CaptureError("no images.bin or images.txt here (nor in sparse/0): not a COLMAP model",
                       file=str(src))


def _from_pycolmap(rec, fname: str) -> tuple[list[ColmapImage], int]:
    out, unposed = [], 0
    for iid, im in rec.images.items():
        has_pose = im.has_pose if not callable(getattr(im, "has_pose", None)) else im.has_pose()
        if not has_pose:
            unposed += 1
            continue
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        x, y, z, w = np.asarray(cfw.rotation.quat, dtype=np.float64)
        frame_id = int(im.frame_id) if getattr(im, "has_frame_id", lambda: False)() else None
        out.append(ColmapImage(int(iid), str(im.name), int(im.camera_id), np.array([w, x, y, z]),
                               np.asarray(cfw.translation, dtype=np.float64), frame_id=frame_id,
                               source=fname, where={"file": fname}))
    return out, unposed


def read_colmap_model(src: str | os.PathLike) -> ColmapModel:
    """Read a COLMAP sparse model directory (binary preferred when both exist)."""
    d = _find_model_dir(Path(src))
    try:
        import pycolmap
    except ImportError:  # pragma: no cover - pycolmap is a dependency
        pycolmap = None
    if (d / "images.bin").is_file():
        fname = str(d / "images.bin")
        walked = walk_images_bin(d / "images.bin")
        cam_ids = walk_cameras_bin(d / "cameras.bin") if (d / "cameras.bin").is_file() else None
        if cam_ids is not None:
            for im in walked:
                if im.camera_id not in cam_ids:
                    raise CaptureError(f"image {im.name!r} names camera {im.camera_id}, not in cameras.bin",
                                       file=fname, row=im.where["row"], column="camera_id")
        images, unposed, reader = None, 0, "lamp"
        if pycolmap is not None and cam_ids is not None:
            try:
                rec = pycolmap.Reconstruction()
                rec.read_binary(str(d))
                images, unposed = _from_pycolmap(rec, fname)
                reader = "pycolmap"
                if len(images) + unposed != len(walked):
                    raise CaptureError(f"pycolmap read {len(images) + unposed} images but the file holds "
                                       f"{len(walked)} records", file=fname)
            except CaptureError:
                raise
            except Exception as e:  # noqa: BLE001 - e.g. missing/corrupt points3D.bin
                log.warning("pycolmap could not read %s (%s); using the images.bin records directly", d, e)
                images = None
        if images is None:
            images, unposed = [], 0
            for im in walked:
                if not np.isfinite(im.qvec_wxyz).all() or not np.isfinite(im.tvec).all():
                    unposed += 1
                    continue
                images.append(im)
        kind = "binary"
    else:
        fname = str(d / "images.txt")
        parsed = parse_images_txt(d / "images.txt")  # precise errors (file, line, field) first
        images, unposed, reader = parsed, 0, "lamp"
        if pycolmap is not None and (d / "cameras.txt").is_file() and (d / "points3D.txt").is_file():
            try:
                rec = pycolmap.Reconstruction()
                rec.read_text(str(d))
                got, unposed = _from_pycolmap(rec, fname)
                rows = {im.image_id: im.where for im in parsed}
                for im in got:
                    im.where = rows.get(im.image_id, im.where)
                images, reader = got, "pycolmap"
            except Exception as e:  # noqa: BLE001 - the careful parser's result stands
                log.info("pycolmap rejected %s (%s); using the parsed images.txt", d, e)
                images, unposed = parsed, 0
        kind = "text"
    if not images:
        raise CaptureError("the model has no posed images", file=fname)
    for im in images:
        n = float(np.linalg.norm(im.qvec_wxyz))
        if not math.isfinite(n) or n < 1e-9:
            raise CaptureError(f"zero or invalid quaternion for image {im.name!r}", file=im.where.get("file"),
                               row=im.where.get("row"), column="QW")
        if abs(n - 1.0) > 1e-3:
            raise CaptureError(f"quaternion norm {n:.6f} is not 1 for image {im.name!r}",
                               file=im.where.get("file"), row=im.where.get("row"), column="QW")
        im.qvec_wxyz = im.qvec_wxyz / n
    names = [im.name for im in images]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise CaptureError(f"image name {dup!r} appears twice", file=fname, column="NAME")
    images.sort(key=lambda im: natural_key(im.name))
    return ColmapModel(path=d, kind=kind, reader=reader, images=images, n_unposed=unposed)


def _find_image_dir(model_dir: Path, image_dir: str | os.PathLike | None) -> Path:
    if image_dir is not None:
        p = Path(image_dir)
        if not p.is_dir():
            raise CaptureError("image directory not found", file=str(p))
        return p
    for cand in (model_dir / "images", model_dir.parent / "images", model_dir.parent.parent / "images"):
        if cand.is_dir():
            return cand
    raise CaptureError(f"no image directory found next to the model (tried images/ in {model_dir}, its "
                       f"parent and grandparent); pass --images DIR", file=str(model_dir))


def import_colmap(src: str | os.PathLike, out: str | os.PathLike, *, site: str, level: str,
                  encoder: str = DEFAULT_ENCODER, image_dir: str | os.PathLike | None = None,
                  align: str | os.PathLike | None = None, frame_id: str = "map", elevation: float = 0.0,
                  overwrite: bool = False) -> Capture:
    """Import a COLMAP sparse model (directory with ``images.bin``/``images.txt``)."""
    model = read_colmap_model(src)
    idir = _find_image_dir(model.path, image_dir)
    fname = str(model.path / ("images.bin" if model.kind == "binary" else "images.txt"))
    srcs = []
    for im in model.images:
        p = idir / im.name
        if not p.is_file():
            raise CaptureError(f"image file {im.name!r} not found in {idir}", file=im.where.get("file", fname),
                               row=im.where.get("row"), column="NAME")
        srcs.append(p)
    # trajectory_step: images of one COLMAP frame (rig snapshot) share a step; else one step each.
    steps, step_of = [], {}
    for im in model.images:
        key = ("frame", im.frame_id) if im.frame_id is not None else ("image", im.image_id)
        if key not in step_of:
            step_of[key] = len(step_of)
        steps.append(step_of[key])
    with CaptureBuilder(Path(out), overwrite=overwrite, sources=(model.path, idir)) as b:
        images = [b.add_image_file(p, im.name) for p, im in zip(srcs, model.images)]
        meta = {"import": {"format": f"colmap-{model.kind}", "source": str(model.path), "reader": model.reader,
                           "image_dir": str(idir), "n_images": len(images),
                           "skipped": {"unposed_images": model.n_unposed} if model.n_unposed else {},
                           "conversion": "R_wc = R_cw^T, t_wc = -R_cw^T t_cw (scalar-first input)"}}
        return b.finish(site=site, level=level, encoder=encoder, poses=model.poses(),
                        ids=[str(im.image_id) for im in model.images], images=images,
                        steps=np.asarray(steps, np.int64), frame_id=frame_id, elevation=elevation,
                        meta=meta, align=align)
