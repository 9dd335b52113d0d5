"""Map bundles (``lamp-bundle/1``): the output of a build and the unit the service loads.

A directory per (site, level), written atomically (built in a temporary directory, then
renamed into place)::

    bundle.json        format, site, level, elevation, encoder, dim, field description,
                       training/graph/sampling summaries, planner settings, sha256 of files
    field.safetensors  the field's weights (safetensors, never pickle)
    graph.npz          sampled nodes (poses, score terms) and edges (u, v, length, polyline)
    traversal.npy      optional: downsampled traversed positions (display, fine-stage support)
    floorplan.yaml     optional: the level's floor plan, a Nav2 map (with floorplan.png;
    floorplan.png      PNG, not PGM: a city's plan is 4 MB as PGM, a few kB as PNG)
    explicit.npy       evaluation part, only with ``lamp build --with-baseline``: capture
                       embeddings at the sampled nodes (the explicit baseline). Listed under
                       ``evaluation_files``, not ``files``: the service copies and loads only
                       ``files``, so it never carries the baseline's data. (Bundles written
                       before this listed it under ``files``; they still load.)

``bundle.json`` states the bytes at rest of every part (``parts``: bytes and role of each
file) and ``served_bytes``, the sum over the parts that answer a query.
Nothing in a bundle is executable; every file's hash is checked on load.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from .errors import BundleError, LampError
from .fsio import replace_dir, staging_dir

FORMAT = "lamp-bundle/3"
"""Written by this version: /1 plus the optional keyframe memory (``keyframes.safetensors``, /2) and
the optional site atoms (``atoms.safetensors``, /3)."""
READABLE_FORMATS = ("lamp-bundle/1", "lamp-bundle/2", FORMAT)
"""Formats this version loads (a /1 bundle is a /3 bundle without keyframes and atoms, a /2 one
without atoms: its "not on this map" confidence uses the coarse scores alone)."""
REQUIRED_FILES = ("field.safetensors", "graph.npz")
OPTIONAL_FILES = ("explicit.npy", "traversal.npy", "keyframes.safetensors", "atoms.safetensors", "floorplan.yaml", "floorplan.png",
                  "floorplan.pgm", "replay.npy")
FLOORPLAN_FILES = ("floorplan.yaml", "floorplan.png")
"""What a bundle's floor plan is written as (``floorplan.pgm``: bundles of the first version)."""
"""``explicit.npy`` here only in bundles written before it became an evaluation part."""
EVALUATION_FILES = ("explicit.npy",)
"""Parts used by evaluation only (``evaluation_files`` in bundle.json); never served."""
PART_ROLES = {"field.safetensors": "field", "graph.npz": "graph", "traversal.npy": "traversal",
              "keyframes.safetensors": "keyframes", "atoms.safetensors": "atoms",
              "explicit.npy": "evaluation", "floorplan.yaml": "floorplan", "floorplan.png": "floorplan",
              "floorplan.pgm": "floorplan", "replay.npy": "update"}
NOT_SERVING_ROLES = ("evaluation", "update")
"""Roles of parts that answer no query: evaluation data, and ``replay.npy`` (the old traversal's camera
poses an update replays, :mod:`lamp_core.replay`; copied with the map, never loaded to answer)."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_bundle(out_dir: str | os.PathLike, *, meta: dict[str, Any], field, graph,
                explicit: np.ndarray | None = None, traversal: np.ndarray | None = None,
                floorplan=None, keyframes: tuple[np.ndarray, np.ndarray] | None = None,
                atoms: np.ndarray | None = None, replay: np.ndarray | None = None) -> Path:
    """Write a bundle atomically. ``meta`` holds site, level, elevation, encoder, embedding_dim and
    any summaries; format, field description, file hashes, map id and creation time are added.
    ``floorplan`` (a :class:`lamp_core.floorplan.FloorPlan`) is stored as a Nav2 map;
    ``keyframes`` ``(poses, embeddings)`` as the keyframe memory (:mod:`lamp_core.keyframes`),
    ``atoms [A, d]`` as the site atoms (:mod:`lamp_core.atoms`), ``replay [R, 7]`` as the poses an
    update replays (:mod:`lamp_core.replay`)."""
    from .field import save_field

    for key in ("site", "level", "encoder", "embedding_dim"):
        if key not in meta:
            raise BundleError(f"bundle metadata lacks {key!r}")
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    with staging_dir(out) as tmp:
        save_field(field, tmp / "field.safetensors")
        graph.save(tmp / "graph.npz")
        if explicit is not None:
            np.save(tmp / "explicit.npy", np.asarray(explicit, dtype=np.float32))
        if traversal is not None:
            np.save(tmp / "traversal.npy", np.asarray(traversal, dtype=np.float32))
        if keyframes is not None and len(keyframes[0]):
            from .keyframes import KEYFRAMES_FILE, save_keyframes

            save_keyframes(tmp / KEYFRAMES_FILE, *keyframes)
        if atoms is not None and len(atoms):
            from .atoms import ATOMS_FILE, save_atoms

            save_atoms(tmp / ATOMS_FILE, atoms)
        if replay is not None and len(replay):
            from .replay import REPLAY_FILE, save_replay

            save_replay(tmp / REPLAY_FILE, replay)
        if floorplan is not None:
            _write_floorplan(floorplan, tmp)
            meta = {**meta, "floorplan": floorplan.to_meta()}
        served = [f for f in REQUIRED_FILES + OPTIONAL_FILES if f not in EVALUATION_FILES]
        files = {f: sha256_file(tmp / f) for f in served if (tmp / f).exists()}
        eval_files = {f: sha256_file(tmp / f) for f in EVALUATION_FILES if (tmp / f).exists()}
        full = {"format": FORMAT, **meta, "field": field.describe(),
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "map_id": meta.get("map_id") or uuid.uuid4().hex, "files": files}
        if eval_files:
            full["evaluation_files"] = eval_files
        full.update(part_sizes(tmp, list(files) + list(eval_files)))
        with open(tmp / "bundle.json.tmp", "w") as fh:
            json.dump(full, fh, indent=2, default=_json_default)
        os.replace(tmp / "bundle.json.tmp", tmp / "bundle.json")
        replace_dir(tmp, out)
    return out


def part_sizes(root: Path, names: list[str]) -> dict[str, Any]:
    """``sizes`` (bytes per file), ``parts`` (bytes and role per file) and ``served_bytes``
    (the parts that answer a query: everything but evaluation parts and the update's replay poses)."""
    sizes = {f: (root / f).stat().st_size for f in names}
    parts = {f: {"bytes": n, "role": PART_ROLES.get(f, "other")} for f, n in sizes.items()}
    served = sum(p["bytes"] for p in parts.values() if p["role"] not in NOT_SERVING_ROLES)
    return {"sizes": sizes, "parts": parts, "served_bytes": served}


def _write_floorplan(plan, directory: Path) -> None:
    from .floorplan import write_nav2_map

    write_nav2_map(plan, directory, yaml_name=FLOORPLAN_FILES[0], image_name=FLOORPLAN_FILES[1])


def attach_floorplan(path: str | os.PathLike, plan) -> Path:
    """Add (or replace) the floor plan of the bundle at ``path``, atomically: the bundle is
    copied (without an earlier plan's files), the plan written as ``floorplan.yaml`` +
    ``floorplan.png`` and ``bundle.json``'s hashes updated, then the copy renamed into place.
    Returns ``path``."""
    root = Path(path)
    meta = verify_bundle(root)
    with staging_dir(root) as tmp:
        old_plan = [f for f in meta["files"] if PART_ROLES.get(f) == "floorplan"]
        names = ["bundle.json", *[f for f in meta["files"] if f not in old_plan],
                 *[f for f in (meta.get("evaluation_files") or {}) if (root / f).is_file()]]
        for f in names:
            shutil.copyfile(root / f, tmp / f)
        _write_floorplan(plan, tmp)
        files = {f: d for f, d in meta["files"].items() if f not in old_plan}
        files.update({f: sha256_file(tmp / f) for f in FLOORPLAN_FILES})
        meta = {**meta, "files": files, "floorplan": plan.to_meta()}
        meta.update(part_sizes(tmp, list(files) + [f for f in (meta.get("evaluation_files") or {})
                                                   if (tmp / f).is_file()]))
        with open(tmp / "bundle.json.tmp", "w") as fh:
            json.dump(meta, fh, indent=2, default=_json_default)
        os.replace(tmp / "bundle.json.tmp", tmp / "bundle.json")
        replace_dir(tmp, root)
    return root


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
    if not isinstance(meta, dict) or meta.get("format") not in READABLE_FORMATS:
        raise BundleError(f"{mp}: format is {meta.get('format') if isinstance(meta, dict) else None!r}, "
                          f"expected one of {', '.join(map(repr, READABLE_FORMATS))} (a newer lamp wrote it? "
                          f"upgrade lamp, or rebuild the bundle with this one)")
    for key in ("site", "level", "encoder", "embedding_dim", "field", "files"):
        if key not in meta:
            raise BundleError(f"{mp}: missing {key!r}")
    return meta


def verify_bundle(path: str | os.PathLike, *, evaluation: bool = False) -> dict[str, Any]:
    """Check every file named in bundle.json against its sha256; returns the metadata.

    Evaluation parts (``evaluation_files``) are checked when ``evaluation`` and present: a
    served copy of a bundle leaves them out.
    """
    root = Path(path)
    meta = read_meta(root)
    files = meta["files"]
    for f in REQUIRED_FILES:
        if f not in files:
            raise BundleError(f"{root}: bundle.json lists no hash for required file {f!r}")
    for f in files:
        if f not in REQUIRED_FILES + OPTIONAL_FILES:
            raise BundleError(f"{root}: unexpected file {f!r} in bundle.json")
    eval_files = meta.get("evaluation_files") or {}
    for f in eval_files:
        if f not in EVALUATION_FILES:
            raise BundleError(f"{root}: unexpected evaluation file {f!r} in bundle.json")
    checks = dict(files)
    if evaluation:
        checks.update({f: d for f, d in eval_files.items() if (root / f).is_file()})
    for f, digest in checks.items():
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


def load_bundle(path: str | os.PathLike, *, device: str = "cpu", verify: bool = True, evaluation: bool = True):
    """Load and verify a bundle; returns a :class:`lamp_core.lampmap.LampMap`.

    ``evaluation=False`` (the service) leaves the explicit baseline's data on disk, even in a
    bundle written before it became an evaluation part.
    """
    from .field import load_field
    from .graph import TopoGraph
    from .lampmap import LampMap

    root = Path(path)
    meta = verify_bundle(root, evaluation=evaluation) if verify else read_meta(root)
    try:
        field = load_field(root / "field.safetensors", meta["field"], device=device)
    except BundleError:
        raise
    except Exception as e:  # noqa: BLE001 - surface as a bundle error
        raise BundleError(f"{root}: cannot load field: {e}") from e
    try:
        graph = TopoGraph.load(root / "graph.npz", lazy_scores=True)
    except Exception as e:  # noqa: BLE001
        raise BundleError(f"{root}: cannot load graph: {e}") from e
    if int(meta["field"]["dim"]) != int(meta["embedding_dim"]):
        raise BundleError(f"{root}: field dim {meta['field']['dim']} != embedding_dim {meta['embedding_dim']}")
    listed = {**meta["files"], **(meta.get("evaluation_files") or {})}
    exp_path = root / "explicit.npy"
    explicit = np.load(exp_path, allow_pickle=False) if evaluation and "explicit.npy" in listed \
        and exp_path.is_file() else None
    traversal = np.load(root / "traversal.npy", allow_pickle=False) if "traversal.npy" in meta["files"] else None
    keyframes = None
    from .keyframes import KEYFRAMES_FILE, load_keyframes

    if KEYFRAMES_FILE in meta["files"]:
        keyframes = load_keyframes(root / KEYFRAMES_FILE, int(meta["embedding_dim"]), half=True)  # as LampMap holds them
    from .atoms import ATOMS_FILE, load_atoms

    atoms = load_atoms(root / ATOMS_FILE, int(meta["embedding_dim"])) if ATOMS_FILE in meta["files"] else None
    floorplan = None
    if FLOORPLAN_FILES[0] in meta["files"]:
        from .floorplan import read_nav2_map

        try:
            floorplan = read_nav2_map(root / FLOORPLAN_FILES[0])
        except LampError as e:
            raise BundleError(f"{root}: cannot read the floor plan: {e}") from None
    lamp_map = LampMap(meta, field, graph, explicit=explicit, traversal=traversal, path=root, keyframes=keyframes,
                       atoms=atoms)
    lamp_map.floorplan = floorplan
    return lamp_map
