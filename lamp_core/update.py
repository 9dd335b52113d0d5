"""Updating a map from a new drive, without the old capture: ``lamp update BUNDLE CAPTURE --out NEW``.

What the update reads: the current bundle and the new capture only.

* **Field.** It starts from the bundle's weights and trains on the new views (the build's vMF
  objective, :func:`lamp_core.train._objective`). So as not to forget the rest of the site, it
  *replays* the old traversal from the field itself: the bundle keeps the old drive's camera
  poses (``replay.npy``, :mod:`lamp_core.replay`; a bundle without them replays its graph nodes and
  keyframes), and the current field's outputs there (``μ₀, κ₀``) are targets of a distillation
  term ``(κ₀/d)·(1 − μ·μ₀) + ½(log κ − log κ₀)²`` — the vMF log-likelihood's direction term at
  the old concentration, plus a pull of log κ to its old value — on the loss's per-dimension scale.
* **Change wins.** A replay target within ``change_radius_m`` (in the floor plane) of a camera of
  the new drive is dropped; up to ``change_radius_m + fade_m`` it is down-weighted linearly. Where
  the new drive looked again, only what it saw now is a target, so a moved object is learnt at its
  new place and forgotten at the old one.
* **Graph.** The new drive is merged into the sampled graph (:func:`lamp_core.graphmerge.merge_graph`):
  joins where the drives meet (within ``join_radius_m``, checked against the bundle's floor plan),
  new nodes where the drive covers new ground. A drive that never meets the graph is refused.
* **Keyframes** of the old map within ``change_radius_m`` of the new drive are dropped (their raw
  embeddings are what changed); the new drive's worst-fitted poses (the bundle's keyframe share)
  join the rest. **Site atoms** (the "not on this map" confidence's atom feature) are refit on the
  new embeddings, the replay targets kept and the kept keyframes: a removed object stops being
  part of the site's vocabulary where nothing shows it any more. The calibration weights
  (``lamp_core.confidence``) are site-independent and stay.
* **Lineage**: ``bundle.json`` gets ``lineage`` (parent map id, bundle sha256, version when the
  service gives it, capture sha256, time, and the parent's own lineage) and ``update`` (a report).

Refused (:class:`lamp_core.graphmerge.UpdateError`, the map is untouched): another encoder or
dimension (``UPDATE_ENCODER_MISMATCH``), another frame (``UPDATE_FRAME_MISMATCH``), another site or
level (``UPDATE_LEVEL_MISMATCH``), a drive that never meets the graph (``UPDATE_DRIVE_DISJOINT``).
The new bundle is written atomically (:func:`lamp_core.bundle.save_bundle`).
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from .build import downsample_path, robot_positions
from .bundle import bundle_digest, load_bundle, read_meta, sha256_file
from .capture import Capture
from .config import require, require_int
from .errors import CaptureError
from .graph import GraphConfig
from .graphmerge import MergeConfig, UpdateError, merge_graph
from .replay import REPLAY_STEP_M, replay_poses
from .sampling import SamplingConfig
from .train import TRAIN_PRESETS, _objective

log = logging.getLogger(__name__)

CAPTURE_HASHED = ("capture.json", "poses.csv", "embeddings.npy")
"""The capture files whose hashes make the capture's sha256 (images are named in poses.csv)."""


@dataclass(frozen=True)
class UpdateConfig:
    """How :func:`update_map` trains and merges."""

    epochs: int = 20
    """Passes over the new drive's poses (each batch also draws as many replay targets) ..."""
    min_steps: int = 300
    """... but at least this many Adam steps (a short drive would otherwise get a few dozen)."""
    batch_size: int = 1024
    """New-drive samples per Adam step (plus ``replay_ratio`` times as many replay targets)."""
    lr: float = 1e-3
    """Adam learning rate at the start (cosine down to 5 %): lower than a build's, the field is trained."""
    replay_ratio: float = 1.0
    """Replay targets per new sample in each batch."""
    replay_weight: float = 1.0
    """Weight of the replay (distillation) term beside the new views' loss."""
    change_radius_m: float = 8.0
    """Replay targets and keyframes closer than this (m, floor plane) to a camera of the new drive are
    dropped (the success radius of the simulated sites: what a camera there sees, the new drive saw)."""
    fade_m: float = 8.0
    """... and replay targets are down-weighted linearly over the next ``fade_m`` metres."""
    replay_step_m: float = REPLAY_STEP_M
    """Spacing of the new drive's poses kept for the next update's replay."""
    traversal_step_m: float = 0.5
    """Spacing of the new drive's traversal kept for display and the fine stage (the build's)."""
    merge: MergeConfig = MergeConfig()
    """Where drives are joined and what is new ground."""
    atom_iterations: int = 5
    """Passes of the site atoms' refit, started from the map's atoms (a build fits them in 20 from scratch)."""
    seed: int = 0
    """Seeds the batch order and the replay draws."""
    max_seconds: float | None = None
    """Wall-clock cap on training (None: none; epochs bound it)."""

    def __post_init__(self) -> None:
        c = "UpdateConfig"
        require_int(self, "epochs", "batch_size", "min_steps", "atom_iterations")
        require_int(self, "seed", lo=0)
        for f in ("lr", "change_radius_m"):
            v = getattr(self, f)
            require(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, c, f, v, "must be a number > 0")
        for f in ("replay_ratio", "replay_weight", "fade_m", "replay_step_m", "traversal_step_m"):
            v = getattr(self, f)
            require(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, c, f, v, "must be a number >= 0")
        require(self.traversal_step_m > 0, c, "traversal_step_m", self.traversal_step_m, "must be > 0")
        require(self.max_seconds is None or (isinstance(self.max_seconds, (int, float)) and self.max_seconds > 0),
                c, "max_seconds", self.max_seconds, "must be None or a number > 0")


def capture_digest(root: str | Path) -> str:
    """sha256 of a capture directory: over the name and sha256 of each of :data:`CAPTURE_HASHED` present."""
    root = Path(root)
    h = hashlib.sha256()
    for name in CAPTURE_HASHED:
        if (root / name).is_file():
            h.update(f"{name}\0{sha256_file(root / name)}\n".encode())
    return h.hexdigest()


def check_applicable(meta: dict[str, Any], capture: Capture) -> None:
    """Refuse (``UpdateError``) a capture of another site or level, frame or encoder than the map's."""
    if capture.site != meta["site"] or capture.level != meta["level"]:
        raise UpdateError(f"the capture is of site {capture.site!r} level {capture.level!r}, the map of site "
                          f"{meta['site']!r} level {meta['level']!r}: an update adds to the same level",
                          code="UPDATE_LEVEL_MISMATCH")
    frame = meta.get("frame_id", "map")
    if capture.frame_id != frame:
        raise UpdateError(f"the capture's poses are in frame {capture.frame_id!r}, the map's in {frame!r}: align "
                          f"the new drive to the map's frame first", code="UPDATE_FRAME_MISMATCH")
    dim = capture.embedding_dim or (capture.embeddings.shape[1] if capture.embeddings is not None else None)
    if capture.encoder != meta["encoder"] or (dim is not None and int(dim) != int(meta["embedding_dim"])):
        raise UpdateError(f"the capture was embedded by {capture.encoder!r} (dim {dim}), the map by "
                          f"{meta['encoder']!r} (dim {meta['embedding_dim']}): one map, one encoder",
                          code="UPDATE_ENCODER_MISMATCH")


def _embeddings(capture: Capture, device: str) -> np.ndarray:
    emb = capture.embeddings
    if emb is None:
        if capture.images is None:
            raise CaptureError("capture has neither embeddings.npy nor images", file=str(capture.root))
        from .embed import ensure_embeddings
        from .encoders import get_encoder

        emb = ensure_embeddings(capture, get_encoder(capture.encoder, device=device), device=device, progress=False)
    emb = np.asarray(emb, dtype=np.float32)
    n = np.linalg.norm(emb, axis=1, keepdims=True)
    if not np.all(np.isfinite(emb)) or np.any(n < 1e-12):
        raise CaptureError("embeddings must be finite and non-zero", file="embeddings.npy")
    return emb / n


def replay_weights(replay_xy: np.ndarray, new_xy: np.ndarray, radius: float, fade: float) -> np.ndarray:
    """``[R]`` weight of each replay target: 0 within ``radius`` of a new camera, rising linearly to 1
    at ``radius + fade`` (a step at ``radius`` when ``fade`` is 0)."""
    if len(replay_xy) == 0:
        return np.zeros(0)
    d = cKDTree(new_xy).query(replay_xy, distance_upper_bound=radius + fade + 1e-9)[0]
    if fade <= 0:
        return (d >= radius).astype(np.float64)
    return np.clip((d - radius) / fade, 0.0, 1.0)


def replay_loss(field, poses: torch.Tensor, mu0: torch.Tensor, logk0: torch.Tensor,
                w: torch.Tensor) -> torch.Tensor:
    """``mean(w · ((κ₀/d)(1 − μ·μ₀) + ½(log κ − log κ₀)²))`` (see the module docstring)."""
    mu, lk = field(poses)
    d = field.cfg.dim
    term = torch.exp(logk0) / d * (1.0 - (mu * mu0).sum(-1)) + 0.5 * (lk - logk0) ** 2
    return (w * term).mean()


def _finetune(field, new_poses: np.ndarray, z: np.ndarray, rp: np.ndarray, mu0: np.ndarray, k0: np.ndarray,
              rw: np.ndarray, cfg: UpdateConfig) -> dict[str, Any]:
    """Train ``field`` in place on the new views plus the weighted replay targets; a report."""
    t0 = time.perf_counter()
    tcfg = TRAIN_PRESETS["default"]  # the build's prior and clipping
    gen = torch.Generator().manual_seed(cfg.seed)
    P = torch.as_tensor(new_poses, dtype=torch.float32)
    Z = torch.as_tensor(z, dtype=torch.float32)
    keep = rw > 0
    RP = torch.as_tensor(rp[keep], dtype=torch.float32)
    RM = torch.as_tensor(mu0[keep], dtype=torch.float32)
    RK = torch.as_tensor(np.log(np.maximum(k0[keep], 1e-6)), dtype=torch.float32)
    RW = torch.as_tensor(rw[keep], dtype=torch.float32)
    n, nr = len(P), len(RP)
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    epochs = max(cfg.epochs, math.ceil(cfg.min_steps / steps_per_epoch))
    total = max(1, steps_per_epoch * epochs)
    opt = torch.optim.Adam(field.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(k, total) / total)))
    nb = int(round(cfg.batch_size * cfg.replay_ratio))
    field.train()
    last = (math.nan, math.nan)
    epochs_run, stop = 0, "epochs"
    for epoch in range(epochs):
        epochs_run = epoch + 1
        order = torch.randperm(n, generator=gen)
        for s in range(steps_per_epoch):
            idx = order[s * cfg.batch_size:(s + 1) * cfg.batch_size]
            loss_new = _objective(field, P[idx], Z[idx], tcfg)
            loss = loss_new
            loss_rep = torch.zeros(())
            if nr and nb and cfg.replay_weight > 0:
                j = torch.randint(nr, (nb,), generator=gen)
                loss_rep = replay_loss(field, RP[j], RM[j], RK[j], RW[j])
                loss = loss + cfg.replay_weight * loss_rep
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(field.parameters(), tcfg.grad_clip or 1.0)
            opt.step()
            sched.step()
            last = (float(loss_new.detach()), float(loss_rep.detach()))
        if cfg.max_seconds is not None and time.perf_counter() - t0 > cfg.max_seconds:
            stop = "max_seconds"
            break
    field.eval()
    return {"epochs_run": epochs_run, "stop_reason": stop, "seconds": time.perf_counter() - t0,
            "new_samples": n, "replay_targets": nr, "last_loss_new": last[0], "last_loss_replay": last[1]}


def update_map(bundle: str | Path, capture: Capture, out: str | Path, cfg: UpdateConfig | None = None, *,
               parent_version: int | None = None, device: str = "cpu") -> tuple[Path, dict[str, Any]]:
    """Write the updated map of ``bundle`` with the drive ``capture`` to ``out``; returns
    ``(out, report)``. Raises :class:`UpdateError` (nothing written) when it cannot apply."""
    from .bundle import save_bundle
    from .keyframes import field_fit, select_keyframes

    cfg = cfg or UpdateConfig()
    t0 = time.perf_counter()
    root = Path(bundle)
    meta = read_meta(root)
    check_applicable(meta, capture)
    lm = load_bundle(root, device=device, evaluation=False)
    emb = _embeddings(capture, device)
    new_poses = np.asarray(capture.poses, dtype=np.float64)
    field = lm.field
    stats: dict[str, Any] = {}

    # Replay targets: the current field at the old traversal's poses.
    from .replay import REPLAY_FILE, load_replay

    if REPLAY_FILE in meta["files"]:
        rp, replay_source = load_replay(root / REPLAY_FILE), "replay"
    else:
        parts = [lm.graph.poses] + ([lm.keyframes[0]] if lm.keyframes is not None else [])
        rp, replay_source = np.concatenate(parts, 0), "graph nodes and keyframes"
    mu0, k0 = field.predict(rp)
    rw = replay_weights(rp[:, :2], new_poses[:, :2], cfg.change_radius_m, cfg.fade_m)
    stats["replay"] = {"source": replay_source, "poses": int(len(rp)), "dropped": int((rw == 0).sum()),
                       "down_weighted": int(((rw > 0) & (rw < 1)).sum())}

    # The graph: join first (a disjoint drive is refused before any training).
    gcfg = GraphConfig(**meta.get("graph_config", {}))
    scfg = SamplingConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                             for k, v in meta.get("sampling", {}).items()})
    old_rows = int(meta.get("capture", {}).get("poses", 0)) or int(lm.graph.source_index.max()) + 1
    old_steps = int(meta.get("capture", {}).get("steps", 0)) or int((lm.graph.step.max() if lm.graph.step is not None else 0)) + 1
    density = lm.graph.num_nodes / max(old_rows, 1)
    merge_cfg = cfg.merge
    merge_graph(lm.graph, new_poses, capture.steps, gcfg, None, scfg, density=density, cfg=merge_cfg,
                traversal=lm.traversal, floorplan=lm.floorplan, check_only=True)  # refuses a drive that never meets the map

    with torch.enable_grad():
        train = _finetune(field, new_poses, emb, rp, mu0, k0, rw, cfg)
    t_train = time.perf_counter()
    field = field.to("cpu").eval()
    graph, merge_report = merge_graph(lm.graph, new_poses, capture.steps, gcfg, field, scfg, density=density,
                                      cfg=merge_cfg, traversal=lm.traversal, floorplan=lm.floorplan,
                                      row_offset=old_rows, step_offset=old_steps)
    t_graph = time.perf_counter()

    # Keyframes: old ones away from the new drive, plus the new drive's worst fitted.
    keyframes, kf_meta = None, meta.get("keyframes")
    frac = float((meta.get("keyframes") or {}).get("fraction", 0.0))
    if lm.keyframes is not None or frac > 0:
        kp = np.zeros((0, 7)) if lm.keyframes is None else lm.keyframes[0]
        ke = np.zeros((0, lm.dim), np.float32) if lm.keyframes is None else lm.keyframes[1]
        stay = replay_weights(kp[:, :2], new_poses[:, :2], cfg.change_radius_m, 0.0) > 0 if len(kp) else \
            np.zeros(0, bool)
        choice = meta.get("keyframes") or {}  # the parent build's keyframe choice (keyframe_choice_meta)
        fit = field_fit(field, new_poses, emb, fit=choice.get("fit", "dominant"))
        idx = select_keyframes(fit, int(round(frac * len(new_poses))), new_poses, emb,
                               spread_m=float(choice.get("spread_m", 0.0)),
                               spread_cos=float(choice.get("spread_cos", 0.95)))
        keyframes = (np.concatenate([kp[stay], new_poses[idx]]), np.concatenate([ke[stay], emb[idx]]))
        kf_meta = {"count": int(len(keyframes[0])), "fraction": frac, "kept_from_parent": int(stay.sum()),
                   "dropped_near_new_drive": int((~stay).sum()), "from_new_drive": int(len(idx)),
                   "fit_cos_mean_new_drive": float(fit.mean()),
                   **{k: choice[k] for k in ("fit", "spread_m", "spread_cos") if k in choice}}
    atoms = lm.atoms
    if atoms is not None:
        from .atoms import fit_atoms

        pool = [emb, mu0[rw > 0]] + ([keyframes[1]] if keyframes is not None else [])
        atoms = fit_atoms(np.concatenate(pool, 0), int(len(lm.atoms)), iterations=cfg.atom_iterations,
                          init=lm.atoms)
    t_kf = time.perf_counter()

    traversal = downsample_path(robot_positions(capture), cfg.traversal_step_m)
    if lm.traversal is not None:
        traversal = np.concatenate([lm.traversal, traversal], 0)
    replay_next = np.concatenate([rp[rw >= 1].astype(np.float32),
                                  replay_poses(new_poses, capture.steps, cfg.replay_step_m)], 0)
    n_steps = int(len(np.unique(capture.steps)))
    lineage = {"parent": {"map_id": meta.get("map_id"), "bundle_sha256": bundle_digest(meta),
                          "created": meta.get("created"), "version": parent_version},
               "capture_sha256": capture_digest(capture.root) if capture.root is not None else None,
               "capture_poses": int(len(capture)),
               "updated": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    history = list((meta.get("lineage") or {}).get("history", []))
    parent_lineage = {k: v for k, v in (meta.get("lineage") or {}).items() if k != "history"}
    if parent_lineage:
        history.append(parent_lineage)
    lineage["history"] = history[-20:]
    lineage["updates"] = len(history) + 1
    new_meta = {k: v for k, v in meta.items() if k not in {
        "format", "field", "files", "evaluation_files", "sizes", "parts", "served_bytes", "created", "map_id",
        "floorplan", "keyframes", "atoms", "update", "lineage"}}
    new_meta["capture"] = {"poses": old_rows + len(capture), "steps": old_steps + n_steps}
    new_meta["graph"] = {**(meta.get("graph") or {}), "nodes": graph.num_nodes, "edges": graph.num_edges}
    new_meta["lineage"] = lineage
    if kf_meta is not None:
        new_meta["keyframes"] = kf_meta
    if atoms is not None:
        new_meta["atoms"] = {"count": int(len(atoms)), "refit": True}
    timing = {"train_s": t_train - t0, "graph_s": t_graph - t_train, "keyframes_atoms_s": t_kf - t_graph}
    new_meta["update"] = {"config": asdict(cfg), "train": train, "merge": merge_report, **stats}
    saved = save_bundle(out, meta=new_meta, field=field, graph=graph, traversal=traversal,
                        floorplan=lm.floorplan, keyframes=keyframes, atoms=atoms, replay=replay_next)
    timing["total_s"] = time.perf_counter() - t0
    return saved, {**new_meta["update"], "lineage": lineage, "timing": timing, "nodes": graph.num_nodes}
