"""Capture -> map bundle: train the field, build the traversal graph, sample it, save."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .atoms import SITE_ATOMS
from .capture import Capture
from .config import require, require_int
from .errors import CaptureError
from .graph import GraphConfig, build_graph
from .keyframes import KEYFRAME_FITS, field_fit, keyframe_choice_meta, select_keyframes
from .presets import fields as preset_fields
from .replay import REPLAY_STEP_M, replay_poses
from .sampling import SamplingConfig, sample_graph
from .train import TRAIN_PRESETS, TrainConfig

log = logging.getLogger(__name__)


KEYFRAME_FRACTION = 0.04
"""Default share of the capture's poses kept as keyframes. On the tuning seed 0 (coarse stage,
margin 0; benchmarks/results/keyframes_seed0.md) success on small objects rose from 30% to 50%
on campus (the dense node map's 50%) from 1% of the poses on, and from 45% to 60% on small
(dense: 60%) from about 4% (400 of 10,948); large objects kept their rate (70%, 50%). 4% of
the poses at fp16 is 1.6 MB on campus, 0.35 MB on small."""


@dataclass(frozen=True)
class BuildConfig:
    field_preset: str = "default"
    """Name in ``lamp_core.field.FIELD_PRESETS`` (architecture; the dimension comes from the capture)."""
    field_overrides: dict[str, Any] = field(default_factory=dict)
    """``FieldConfig`` fields that replace the preset's (e.g. ``{"grid_finest_m": 0.5}``)."""
    train: TrainConfig = field(default_factory=lambda: TRAIN_PRESETS["default"])
    """Trainer settings."""
    graph: GraphConfig = field(default_factory=GraphConfig)
    """Keyframe graph settings."""
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    """Graph sampling settings (method and node count)."""
    traversal_step_m: float = 0.5
    """Spacing (m) of the downsampled traversal kept in the bundle for display and the fine stage."""
    keyframe_fraction: float = KEYFRAME_FRACTION
    """Fraction of the capture's poses kept as the keyframe memory: those the trained field fits
    worst, with their own embeddings (fp16; ``lamp_core.keyframes``). 0: none."""
    keyframe_fit: str = "dominant"
    """How a mixture field's fit of a pose is rated for the keyframe choice (``lamp_core.keyframes.
    KEYFRAME_FITS``): "dominant" (the components a query scores) or "best" (any component)."""
    keyframe_spread_m: float = 0.0
    """> 0: a worst-fitted pose within this distance (m) of a kept keyframe whose embedding it nearly
    repeats (cosine > ``keyframe_spread_cos``) is skipped for the next one (same count); 0: off."""
    keyframe_spread_cos: float = 0.95
    """The cosine above which two keyframes within ``keyframe_spread_m`` count as repeats."""
    site_atoms: int = SITE_ATOMS
    """Atoms of the site dictionary fitted to the capture's embeddings, for the "not on this map"
    confidence (fp16; ``lamp_core.atoms``). 0: none (the confidence uses the coarse scores alone)."""
    found_vocabulary: bool = False
    """Calibrate "not on this map" for this site at build time (``lamp_core.found_calibration``): the
    shipped generic vocabulary, encoded with the capture's encoder and scored against the map,
    standardises the confidence features; the weights go into ``bundle.json`` (``found_calibration``).
    False: the fixed calibration of ``lamp_core.confidence``."""
    replay_step_m: float = REPLAY_STEP_M
    """Spacing (m driven) of the camera poses kept as ``replay.npy`` for ``lamp update``
    (``lamp_core.replay``; not served). 0: every pose; None: none kept."""

    def __post_init__(self) -> None:
        from .field import FIELD_PRESETS

        require(self.field_preset in FIELD_PRESETS, "BuildConfig", "field_preset", self.field_preset,
                f"must be one of {sorted(FIELD_PRESETS)}")
        require(self.traversal_step_m > 0, "BuildConfig", "traversal_step_m", self.traversal_step_m, "must be > 0")
        require(isinstance(self.keyframe_fraction, (int, float)) and 0.0 <= self.keyframe_fraction <= 1.0,
                "BuildConfig", "keyframe_fraction", self.keyframe_fraction, "must be a number in [0, 1]")
        require(self.keyframe_fit in KEYFRAME_FITS, "BuildConfig", "keyframe_fit", self.keyframe_fit,
                f"must be one of {KEYFRAME_FITS}")
        require(isinstance(self.keyframe_spread_m, (int, float)) and 0.0 <= self.keyframe_spread_m < float("inf"),
                "BuildConfig", "keyframe_spread_m", self.keyframe_spread_m, "must be a finite number >= 0")
        require(isinstance(self.keyframe_spread_cos, (int, float)) and -1.0 <= self.keyframe_spread_cos <= 1.0,
                "BuildConfig", "keyframe_spread_cos", self.keyframe_spread_cos, "must be a number in [-1, 1]")
        require_int(self, "site_atoms", lo=0)
        require(self.replay_step_m is None or (isinstance(self.replay_step_m, (int, float))
                                               and self.replay_step_m >= 0), "BuildConfig", "replay_step_m",
                self.replay_step_m, "must be None or a number >= 0")

    @staticmethod
    def preset(name: str, **overrides: Any) -> "BuildConfig":
        if name not in BUILD_PRESETS:
            raise ValueError(f"unknown build preset {name!r}; choose from {sorted(BUILD_PRESETS)}")
        cfg = BUILD_PRESETS[name]
        if overrides:
            d = {f: getattr(cfg, f) for f in cfg.__dataclass_fields__}
            d.update(overrides)
            cfg = BuildConfig(**d)
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _preset(spec: dict[str, Any]) -> BuildConfig:
    """A build preset of ``lamp_core.presets`` as a :class:`BuildConfig`."""
    kw: dict[str, Any] = {}
    if "train" in spec or "train_overrides" in spec:
        kw["train"] = replace(TRAIN_PRESETS[spec.pop("train", "default")], **spec.pop("train_overrides", {}))
    if "n_nodes" in spec:
        kw["sampling"] = SamplingConfig(n_nodes=spec.pop("n_nodes"))
    return BuildConfig(**kw, **spec)


def _presets() -> dict[str, BuildConfig]:
    return {name: _preset(spec) for name, spec in preset_fields("build").items()}


BUILD_PRESETS: dict[str, BuildConfig] = _presets()


def robot_positions(capture: Capture) -> np.ndarray:
    """Mean camera position of each trajectory step, in step order ``[S, 3]``."""
    steps = capture.steps
    uniq, inv = np.unique(steps, return_inverse=True)
    pos = np.zeros((len(uniq), 3))
    np.add.at(pos, inv, capture.poses[:, :3])
    pos /= np.bincount(inv, minlength=len(uniq))[:, None]
    return pos


def rig_heading_offsets(capture: Capture, bin_deg: float = 5.0) -> list[float]:
    """Heading offsets (rad, in [0, 2π), 0 first) between the cameras of one robot pose.

    The most common set of camera headings relative to a step's first camera, closed under
    differences (so it holds relative to any camera of the rig): four cameras 90° apart give
    [0, π/2, π, 3π/2]; one camera gives [0].
    """
    from collections import Counter

    from .geometry import yaw_from_camera_quat

    yaw = yaw_from_camera_quat(capture.poses[:, 3:])
    steps = capture.steps
    order = np.argsort(steps, kind="stable")
    uniq, first = np.unique(steps[order], return_index=True)
    sets: Counter = Counter()
    bounds = list(first) + [len(order)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        y = yaw[order[a:b]]
        rel = np.round(np.degrees((y - y[0]) % (2 * np.pi)) / bin_deg) * bin_deg % 360
        sets[tuple(sorted(set(rel.tolist())))] += 1
    common = np.array(sets.most_common(1)[0][0])
    diffs = {round(float((a - b) % 360), 6) for a in common for b in common}
    return [float(np.radians(d)) for d in sorted(diffs)]


def downsample_path(points: np.ndarray, step: float) -> np.ndarray:
    keep = [0]
    last = points[0]
    for i in range(1, len(points)):
        if np.linalg.norm(points[i] - last) >= step:
            keep.append(i)
            last = points[i]
    return points[keep]


class _Stages:
    """Announces each build stage and its duration (stderr when ``progress``; always logged)."""

    def __init__(self, progress: bool) -> None:
        self.progress = progress
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str, detail: str = ""):
        import contextlib
        import sys

        @contextlib.contextmanager
        def stage():
            msg = f"build: {name}" + (f" ({detail})" if detail else "")
            log.info("%s ...", msg)
            if self.progress:
                print(f"{msg} ...", file=sys.stderr, flush=True)
            t = time.perf_counter()
            yield
            dt = time.perf_counter() - t
            self.seconds[name] = self.seconds.get(name, 0.0) + dt
            log.info("%s: %.1f s", msg, dt)
            if self.progress:
                print(f"{msg}: done in {dt:.1f} s", file=sys.stderr, flush=True)

        return stage()


def build_map(capture: Capture, cfg: BuildConfig, out_dir: str | Path, *, progress: bool = True,
              device: str = "cpu", with_baseline: bool = False,
              on_progress: Callable[[str, float], None] | None = None) -> tuple[Path, dict[str, Any]]:
    """Build a bundle from ``capture``; returns ``(bundle_dir, report)``.

    ``with_baseline`` also stores the explicit baseline's node embeddings (``explicit.npy``,
    an evaluation part the service never loads). Progress (when ``progress``) names every
    stage: embedding, training (with its own bar), graph, sampling, saving.
    ``on_progress(stage, fraction)`` (optional) hears the stage and the build's overall
    fraction done in [0, 1] (training counts as 0.05-0.85, by epochs), e.g. for ``/readyz``.
    """
    say = on_progress or (lambda stage, fraction: None)
    from .bundle import save_bundle
    from .field import field_preset
    from .floorplan import find_nav2_map, read_nav2_map
    from .train import train_field

    stages = _Stages(progress)
    t0 = time.perf_counter()
    emb = capture.embeddings
    random_weights = bool(capture.meta.get("random_weights", False))
    if emb is None:
        if capture.images is None:
            raise CaptureError("capture has neither embeddings.npy nor images", file=str(capture.root))
        from .embed import ensure_embeddings
        from .encoders import get_encoder

        enc = get_encoder(capture.encoder, device=device)
        random_weights = random_weights or bool(getattr(enc, "random_weights", False))
        with stages("embedding images", f"{len(capture)} images"):
            emb = ensure_embeddings(capture, enc, device=device, progress=progress)
    if capture.embedding_dim is not None and emb.shape[1] != capture.embedding_dim:
        raise CaptureError(f"embeddings have dimension {emb.shape[1]}, capture.json says {capture.embedding_dim}",
                           file="embeddings.npy")
    dim = int(emb.shape[1])
    fcfg = field_preset(cfg.field_preset, dim, **cfg.field_overrides)
    train_cfg = cfg.train if device == "cpu" else TrainConfig(**{**asdict(cfg.train), "device": device})
    if progress != train_cfg.progress:
        train_cfg = TrainConfig(**{**asdict(train_cfg), "progress": progress})
    with stages("training", f"{len(capture)} poses, dim {dim}, up to {train_cfg.epochs} epochs"):
        say("training", 0.05)
        field_model, report = train_field(capture.poses, emb, fcfg, train_cfg,
                                          on_epoch=lambda e, n: say("training", 0.05 + 0.8 * e / max(n, 1)))
        field_model = field_model.to("cpu").eval()
    t1 = time.perf_counter()
    say("graph", 0.85)
    with stages("graph", f"{len(capture)} poses"):
        full = build_graph(capture.poses, capture.steps, cfg.graph)
        full_connected = full.is_connected()
        if not full_connected:
            full = full.largest_component()
    keep = cfg.sampling.n_nodes or f"{cfg.sampling.fraction:.0%}"
    with stages("sampling", f"{cfg.sampling.method}: {keep} of {full.num_nodes} nodes"):
        sampled = sample_graph(full, field_model, cfg.sampling)
    t2 = time.perf_counter()
    explicit = emb[sampled.source_index] if with_baseline else None
    keyframes, kf_meta = None, None
    if cfg.keyframe_fraction > 0:
        with stages("keyframes", f"{cfg.keyframe_fraction:.1%} of {len(capture)} poses"):
            fit = field_fit(field_model, capture.poses, emb, fit=cfg.keyframe_fit)
            idx = select_keyframes(fit, int(round(cfg.keyframe_fraction * len(capture))), capture.poses, emb,
                                   spread_m=cfg.keyframe_spread_m, spread_cos=cfg.keyframe_spread_cos)
            keyframes = (capture.poses[idx], emb[idx])
            kf_meta = {"count": int(len(idx)), "fraction": float(cfg.keyframe_fraction),
                       "fit_cos_mean": float(fit.mean()),
                       "fit_cos_max_kept": float(fit[idx].max()) if len(idx) else None,
                       **keyframe_choice_meta(cfg)}
    atoms = None
    if cfg.site_atoms > 0:
        from .atoms import fit_atoms

        with stages("atoms", f"{cfg.site_atoms} atoms of {len(capture)} embeddings"):
            atoms = fit_atoms(emb, cfg.site_atoms)
    traversal = downsample_path(robot_positions(capture), cfg.traversal_step_m)
    meta = {
        "site": capture.site, "level": capture.level, "elevation": capture.elevation,
        "frame_id": capture.frame_id, "encoder": capture.encoder, "embedding_dim": dim,
        "simulated": bool(capture.meta.get("simulated", False)), "random_weights": random_weights,
        "training": report.to_dict(),
        "graph": {"full_nodes": full.num_nodes, "full_edges": full.num_edges,
                  "full_connected": full_connected, "nodes": sampled.num_nodes, "edges": sampled.num_edges},
        "graph_config": asdict(cfg.graph), "sampling": asdict(cfg.sampling),
        "capture": {"poses": len(capture), "steps": int(len(np.unique(capture.steps)))},
        "rig": {"heading_offsets_rad": rig_heading_offsets(capture)},
    }
    if kf_meta is not None:
        meta["keyframes"] = kf_meta
    if atoms is not None:
        meta["atoms"] = {"count": int(len(atoms))}
    if cfg.found_vocabulary:
        from .encoders import get_encoder
        from .found_calibration import calibrate_map
        from .lampmap import LampMap

        with stages("found calibration", "generic vocabulary against the map"):
            lm = LampMap(meta, field_model, sampled, traversal=traversal, keyframes=keyframes, atoms=atoms)
            cal = calibrate_map(lm.planner, get_encoder(capture.encoder))
        meta["found_calibration"] = cal["calibration"]
        meta["found_vocabulary"] = {"size": cal["vocabulary_size"], "stats": cal["stats"]}
    t3 = time.perf_counter()
    floorplan = None
    plan_yaml = find_nav2_map(capture.root) if capture.root is not None else None
    if plan_yaml is not None:  # a Nav2 map next to the capture is the level's floor plan
        floorplan = read_nav2_map(plan_yaml)
    say("saving", 0.97)
    with stages("saving", str(out_dir)):
        out = save_bundle(out_dir, meta=meta, field=field_model, graph=sampled, explicit=explicit,
                          traversal=traversal, floorplan=floorplan, keyframes=keyframes, atoms=atoms,
                          replay=None if cfg.replay_step_m is None else
                          replay_poses(capture.poses, capture.steps, cfg.replay_step_m))
    say("saved", 1.0)
    t4 = time.perf_counter()
    timing = {"train_s": t1 - t0, "graph_s": t2 - t1, "save_s": t4 - t3, "total_s": t4 - t0,
              "stages_s": stages.seconds}
    from .bundle import read_meta

    saved = read_meta(out)
    return out, {**meta, "timing": timing, "parts": saved["parts"], "served_bytes": saved["served_bytes"]}
