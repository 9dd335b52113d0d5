"""The embedding stage: image embeddings of a capture, cached and resumable.

:func:`ensure_embeddings` encodes every image of a capture with an image encoder and
returns ``[N, d]`` float32 unit rows, row ``i`` for ``poses.csv`` row ``i``. Several
cameras of one robot pose (rows sharing a ``trajectory_step``) are simply separate rows:
each camera has its own pose and its own embedding.

Cache layout (default ``<capture>/.lamp-cache/<sanitised encoder id>/``)::

    manifest.json                  {"format": "lamp-embed-cache/1", "encoder", "dim",
                                    "n_rows", "chunk_rows", "done_chunks"}
    chunk_<start>_<stop>_<fp>.npy  float32 [stop - start, d] for rows start..stop-1

Each chunk file is written to a temporary name and moved into place with
``os.replace``, so a chunk file is either complete or absent. ``<fp>`` fingerprints the
chunk's image paths, sizes and modification times: a chunk whose images changed is
recomputed, all others are reused. An interrupted run (Ctrl-C, crash, a failing image)
therefore loses at most the chunk in flight, and a rerun encodes only the rows not yet
done. The manifest (also replaced atomically) is a summary; the chunk files are the
truth.
"""

from __future__ import annotations

import hashlib
import json
import logging
import io
import os
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from .capture import Capture
from .encoders import get_encoder
from .errors import CaptureError, EncoderError
from .fsio import atomic_write_bytes

log = logging.getLogger(__name__)

CACHE_FORMAT = "lamp-embed-cache/1"
CACHE_DIRNAME = ".lamp-cache"
_CHUNK_RE = re.compile(r"^chunk_(\d+)_(\d+)_([0-9a-f]{16})\.npy$")


def sanitize_encoder_id(encoder_id: str) -> str:
    """A file-name-safe form of an encoder id (``open_clip:ViT-B-32:x`` -> ``open_clip__ViT-B-32__x``)."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", encoder_id.replace(":", "__"))
    return s.strip("._") or "encoder"


def default_cache_dir(capture: Capture, encoder_id: str) -> Path:
    if capture.root is None:
        raise CaptureError("capture has no directory (root); pass cache_dir explicitly")
    return Path(capture.root) / CACHE_DIRNAME / sanitize_encoder_id(encoder_id)


def _atomic_save_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def _chunk_fingerprint(capture: Capture, start: int, stop: int) -> str:
    h = hashlib.sha256()
    for i in range(start, stop):
        p = capture.image_path(i)
        try:
            st = p.stat()
        except OSError:
            raise CaptureError(f"image file {capture.images[i]!r} not found", file="poses.csv",
                               row=i + 1, column="image") from None
        h.update(f"{capture.images[i]}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def _load_image(capture: Capture, i: int):
    from PIL import Image, UnidentifiedImageError

    p = capture.image_path(i)
    try:
        with Image.open(p) as im:
            return im.convert("RGB")
    except FileNotFoundError:
        raise CaptureError(f"image file {capture.images[i]!r} not found", file="poses.csv",
                           row=i + 1, column="image") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise CaptureError(f"cannot decode image {str(p)!r}: {e}", file="poses.csv", row=i + 1,
                           column="image") from None


def _valid_chunk(path: Path, rows: int, dim: int) -> np.ndarray | None:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception:  # noqa: BLE001 - a damaged chunk is simply recomputed
        return None
    if arr.shape != (rows, dim) or arr.dtype != np.float32 or not np.isfinite(arr).all():
        return None
    return arr


def _check_output(emb: Any, n: int, encoder_id: str, dim: int) -> np.ndarray:
    emb = np.asarray(emb, dtype=np.float32)
    if emb.shape != (n, dim):
        raise EncoderError(f"encoder {encoder_id} returned shape {emb.shape} for {n} images, "
                           f"expected ({n}, {dim})")
    if not np.isfinite(emb).all():
        raise EncoderError(f"encoder {encoder_id} returned non-finite embeddings")
    norms = np.linalg.norm(emb, axis=1, keepdims=True)
    if (norms < 1e-8).any():
        raise EncoderError(f"encoder {encoder_id} returned a zero embedding")
    return (emb / norms).astype(np.float32)


def ensure_embeddings(capture: Capture, encoder=None, *, device: str = "cpu", batch_size: int = 32,
                      progress: bool = True, cache_dir: str | os.PathLike | None = None,
                      write_to_capture: bool = False) -> np.ndarray:
    """Image embeddings of ``capture``: ``[N, d]`` float32 unit rows (row i <-> poses.csv row i).

    ``encoder`` is an image encoder object or id (default: ``capture.encoder``, built with
    :func:`lamp_core.encoders.get_encoder` on ``device``). When the capture already holds
    embeddings from that same encoder they are returned as they are. Otherwise images are
    encoded in batches of ``batch_size`` with a progress bar, each chunk saved atomically
    in ``cache_dir`` (default ``<capture>/.lamp-cache/<encoder>/``), so a rerun after an
    interruption resumes where it stopped. With ``write_to_capture`` the result is also
    written to ``<capture>/embeddings.npy`` (and ``capture.json``'s ``encoder`` and
    ``embedding_dim`` updated), both atomically.
    """
    if not isinstance(batch_size, int) or batch_size <= 0:
        raise EncoderError(f"batch_size = {batch_size!r}: must be a positive integer")
    if encoder is None:
        encoder = capture.encoder
    if isinstance(encoder, str):
        encoder = get_encoder(encoder, device=device)
    enc_id, dim = str(encoder.id), int(encoder.dim)
    n = len(capture)

    if capture.embeddings is not None and capture.encoder == enc_id:
        if capture.embeddings.shape != (n, dim):
            raise CaptureError(f"embeddings have shape {capture.embeddings.shape} but encoder {enc_id} "
                               f"gives ({n}, {dim})", file="embeddings.npy")
        return np.asarray(capture.embeddings, dtype=np.float32)
    if capture.images is None:
        raise CaptureError(f"capture has no images to embed with {enc_id} (and no embeddings from it)",
                           file="poses.csv", column="image")
    if not hasattr(encoder, "embed_images"):
        raise EncoderError(f"encoder {enc_id} is text-only; image captures need an image encoder such as "
                           f"open_clip:ViT-B-32:laion2b_s34b_b79k")

    cdir = Path(cache_dir) if cache_dir is not None else default_cache_dir(capture, enc_id)
    cdir.mkdir(parents=True, exist_ok=True)
    manifest_path = cdir / "manifest.json"
    chunk_rows = batch_size
    if manifest_path.is_file():
        try:
            man = json.loads(manifest_path.read_text())
            if (man.get("format") == CACHE_FORMAT and man.get("encoder") == enc_id
                    and man.get("dim") == dim and isinstance(man.get("chunk_rows"), int)
                    and man["chunk_rows"] > 0):
                chunk_rows = man["chunk_rows"]  # keep the cache's layout so its chunks stay usable
        except (OSError, json.JSONDecodeError):
            pass

    bounds = [(s, min(s + chunk_rows, n)) for s in range(0, n, chunk_rows)]
    fps = [_chunk_fingerprint(capture, s, e) for s, e in bounds]
    names = [f"chunk_{s:07d}_{e:07d}_{fp}.npy" for (s, e), fp in zip(bounds, fps)]
    out = np.zeros((n, dim), np.float32)  # [N, d]
    todo: list[int] = []
    for k, ((s, e), name) in enumerate(zip(bounds, names)):
        arr = _valid_chunk(cdir / name, e - s, dim) if (cdir / name).is_file() else None
        if arr is None:
            todo.append(k)
        else:
            out[s:e] = arr
    # Drop stale chunks (other layouts, changed images) and temporary files a killed run left
    # behind (older than an hour, so a concurrent writer's file is not touched).
    keep = set(names)
    now = time.time()
    for p in cdir.iterdir():
        stale_tmp = p.name.startswith(".") and p.suffix in (".tmp", ".npy")
        if stale_tmp:
            try:
                stale_tmp = now - p.stat().st_mtime > 3600
            except OSError:
                stale_tmp = False
        if stale_tmp or (_CHUNK_RE.match(p.name) and p.name not in keep):
            try:
                p.unlink()
            except OSError:
                pass

    def write_manifest(done: int) -> None:
        man = {"format": CACHE_FORMAT, "encoder": enc_id, "dim": dim, "n_rows": n,
               "chunk_rows": chunk_rows, "done_chunks": done, "total_chunks": len(bounds)}
        atomic_write_bytes(manifest_path, json.dumps(man, indent=2).encode())

    done = len(bounds) - len(todo)
    write_manifest(done)
    if todo:
        from tqdm.auto import tqdm

        rows_done = sum(e - s for k, (s, e) in enumerate(bounds) if k not in set(todo))
        if rows_done:
            log.info("embedding cache %s: resuming, %d of %d rows already done", cdir, rows_done, n)
        bar = tqdm(total=n, initial=rows_done, desc=f"embedding images ({enc_id})", unit="img",
                   disable=not progress, dynamic_ncols=True)
        try:
            for k in todo:
                s, e = bounds[k]
                parts = []
                for b in range(s, e, batch_size):
                    idx = range(b, min(b + batch_size, e))
                    imgs = [_load_image(capture, i) for i in idx]
                    parts.append(_check_output(encoder.embed_images(imgs), len(imgs), enc_id, dim))
                    bar.update(len(imgs))
                arr = np.concatenate(parts, axis=0)  # [e - s, d]
                _atomic_save_npy(cdir / names[k], arr)
                out[s:e] = arr
                done += 1
                write_manifest(done)
        finally:
            bar.close()

    if write_to_capture:
        write_capture_embeddings(capture, out, enc_id)
    return out


def write_capture_embeddings(capture: Capture, embeddings: np.ndarray, encoder_id: str) -> Path:
    """Write ``embeddings.npy`` into the capture directory and record the encoder in
    ``capture.json`` (each file replaced atomically)."""
    if capture.root is None:
        raise CaptureError("capture has no directory (root) to write embeddings.npy into")
    root = Path(capture.root)
    emb = np.asarray(embeddings, dtype=np.float32)
    if emb.ndim != 2 or len(emb) != len(capture):
        raise CaptureError(f"embeddings of shape {emb.shape} for {len(capture)} poses", file="embeddings.npy")
    meta_path = root / "capture.json"
    meta = json.loads(meta_path.read_text())
    meta["encoder"] = encoder_id
    meta["embedding_dim"] = int(emb.shape[1])
    _atomic_save_npy(root / "embeddings.npy", emb)
    atomic_write_bytes(meta_path, json.dumps(meta, indent=2).encode())
    return root / "embeddings.npy"
