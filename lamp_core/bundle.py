"""Map bundles (``lamp-bundle/1``): the output of a build and the unit the service loads.

A directory per (site, level), written atomically (built in a temporary directory, then
renamed into place)::

    bundle.json        format, site, level, elevation, encoder, dim, field description,
                       training/graph/sampling summaries, planner settings, sha256 of files
    field.safetensors  the field's weights (safetensors, never pickle)
    graph.npz          sampled nodes (poses, score terms) and edges (u, v, length, polyline)
    explicit.npy       optional: capture embeddings at the sampled nodes (explicit baseline)
    traversal.npy      optional: downsampled traversed positions (display, fine-stage support)

Nothing in a bundle is executable; every file's hash is checked on load.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from .capture import replace_dir
from .errors import BundleError

FORMAT = "lamp-bundle/1"
REQUIRED_FILES = ("field.safetensors", "graph.npz")
OPTIONAL_FILES = ("explicit.npy", "traversal.npy")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_bundle(out_dir: str | os.PathLike, *, meta: dict[str, Any], field, graph,
                explicit: np.ndarray | None = None, traversal: np.ndarray | None = None) -> Path:
    """Write a bundle atomically. ``meta`` holds site, level, elevation, encoder, embedding_dim and
    any summaries; format, field description, file hashes, map id and creation time are added."""
    from .field import save_field

    for key in ("site", "level", "encoder", "embedding_dim"):
        if key not in meta:
            raise BundleError(f"bundle metadata lacks {key!r}")
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        save_field(field, tmp / "field.safetensors")
        graph.save(tmp / "graph.npz")
        if explicit is not None:
            np.save(tmp / "explicit.npy", np.asarray(explicit, dtype=np.float32))
        if traversal is not None:
            np.save(tmp / "traversal.npy", np.asarray(traversal, dtype=np.float32))
        files = {f: sha256_file(tmp / f) for f in REQUIRED_FILES + OPTIONAL_FILES if (tmp / f).exists()}
        full = {"format": FORMAT, **meta, "field": field.describe(),
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "map_id": meta.get("map_id") or uuid.uuid4().hex, "files": files}
        full["sizes"] = {f: (tmp / f).stat().st_size for f in files}
        with open(tmp / "bundle.json.tmp", "w") as fh:
            json.dump(full, fh, indent=2, default=_json_default)
        os.replace(tmp / "bundle.json.tmp", tmp / "bundle.json")
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    root = Path(path)
    mp = root / "bundle.json"
    if not mp.is_file():
        raise BundleError(f"{root}: not a map bundle (no bundle.json)")
    try:
        meta = json.loads(mp.read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"{mp}: invalid JSON: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise BundleError(f"{mp}: format is {meta.get('format') if isinstance(meta, dict) else None!r}, "
                          f"expected {FORMAT!r}")
    for key in ("site", "level", "encoder", "embedding_dim", "field", "files"):
        if key not in meta:
            raise BundleError(f"{mp}: missing {key!r}")
    return meta


def verify_bundle(path: str | os.PathLike) -> dict[str, Any]:
    """Check every file named in bundle.json against its sha256; returns the metadata."""
    root = Path(path)
    meta = read_meta(root)
    files = meta["files"]
    for f in REQUIRED_FILES:
        if f not in files:
            raise BundleError(f"{root}: bundle.json lists no hash for required file {f!r}")
    for f, digest in files.items():
        if f not in REQUIRED_FILES + OPTIONAL_FILES:
            raise BundleError(f"{root}: unexpected file {f!r} in bundle.json")
        fp = root / f
        if not fp.is_file():
            raise BundleError(f"{root}: missing file {f!r}")
        got = sha256_file(fp)
        if got != digest:
            raise BundleError(f"{root}: sha256 mismatch for {f!r}: bundle.json says {digest[:12]}…, "
                              f"file has {got[:12]}… (corrupt or modified)")
    return meta


def bundle_digest(meta: dict[str, Any]) -> str:
    """One hash for the whole bundle (over the file hashes)."""
    return hashlib.sha256(json.dumps(meta["files"], sort_keys=True).encode()).hexdigest()


def load_bundle(path: str | os.PathLike, *, device: str = "cpu", verify: bool = True):
    """Load and verify a bundle; returns a :class:`lamp_core.lampmap.LampMap`."""
    from .field import load_field
    from .graph import TopoGraph
    from .lampmap import LampMap

    root = Path(path)
    meta = verify_bundle(root) if verify else read_meta(root)
    try:
        field = load_field(root / "field.safetensors", meta["field"], device=device)
    except BundleError:
        raise
    except Exception as e:  # noqa: BLE001 - surface as a bundle error
        raise BundleError(f"{root}: cannot load field: {e}") from e
    try:
        graph = TopoGraph.load(root / "graph.npz")
    except Exception as e:  # noqa: BLE001
        raise BundleError(f"{root}: cannot load graph: {e}") from e
    if int(meta["field"]["dim"]) != int(meta["embedding_dim"]):
        raise BundleError(f"{root}: field dim {meta['field']['dim']} != embedding_dim {meta['embedding_dim']}")
    explicit = np.load(root / "explicit.npy", allow_pickle=False) if "explicit.npy" in meta["files"] else None
    traversal = np.load(root / "traversal.npy", allow_pickle=False) if "traversal.npy" in meta["files"] else None
    return LampMap(meta, field, graph, explicit=explicit, traversal=traversal, path=root)
