"""What ``lamp bench paper`` runs: bench presets and the list of method / ablation variants.

A :class:`Variant` is one row of a table: a method kind (``implicit``, ``node``, ``grid``)
plus overrides. Adding a variant is one line in :func:`default_variants`:

* ``planner``: :class:`lamp_core.planner.PlannerConfig` fields (implicit map, query time);
* ``build``: :class:`lamp_core.build.BuildConfig` fields (e.g. ``field_preset``) or
  :class:`lamp_core.train.TrainConfig` fields (e.g. ``prior_scaling``): the field is
  retrained (and cached) for each distinct set;
* ``sampling``: :class:`lamp_core.sampling.SamplingConfig` fields (``method``, ``weights``):
  the graph is re-sampled from the same trained field;
* ``without``: bundle parts the implicit map answers without (``"keyframes"``, ``"atoms"``):
  neither loaded nor charged (the paper's map has neither);
* ``baseline``: node maps ``{"nodes": "count" | "memory" | "dense" | "fraction", "select":
  <sampling method>[, "fraction": <share of the keyframes>][, "approach_m": <m, default the planner's>]}``; grid maps ``{"cell_m": <m> | "memory"}`` plus any
  :class:`lamp_core.baselines.GridConfig` field, and ``"observe": "image"`` (default: the image-level
  embedding over the frustum) | ``"objects"`` (the capture's per-object observations at their
  ranges, :meth:`lamp_core.baselines.GridMap.build_observed`). Both take ``"precision": "fp16" | "fp32"``, the
  storage precision of their vectors (default fp16, the implicit map's; ``"fp32"`` reproduces
  the reports before the precision was matched).

Variants whose overrides come to the same configuration are evaluated once.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..config import require, require_int
from ..presets import fields as preset_fields

KINDS = ("implicit", "node", "grid")
OPTIONAL_PARTS = ("keyframes", "atoms")
"""Bundle part roles an implicit row can answer without (:attr:`Variant.without`)."""
GROUPS = ("main", "sizes", "samplers", "coarse", "fine", "paper", "prior", "field")
"""Tables of the report, in order."""


@dataclass(frozen=True)
class Variant:
    name: str
    """Row label."""
    group: str
    """Table the row belongs to (one of :data:`GROUPS`)."""
    kind: str
    """``implicit``, ``node`` or ``grid``."""
    planner: dict[str, Any] = field(default_factory=dict)
    build: dict[str, Any] = field(default_factory=dict)
    sampling: dict[str, Any] = field(default_factory=dict)
    baseline: dict[str, Any] = field(default_factory=dict)
    without: tuple[str, ...] = ()
    """Bundle parts (of :data:`OPTIONAL_PARTS`) the implicit map answers without: not loaded, not charged."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "without", tuple(self.without))
        require(self.kind in KINDS, "Variant", "kind", self.kind, f"must be one of {KINDS}")
        require(set(self.without) <= set(OPTIONAL_PARTS) and (self.kind == "implicit" or not self.without),
                "Variant", "without", self.without, f"implicit rows only, parts of {OPTIONAL_PARTS}")
        require(self.group in GROUPS, "Variant", "group", self.group, f"must be one of {GROUPS}")
        require(self.kind == "implicit" or not self.planner, "Variant", "planner", self.planner,
                "planner overrides apply to the implicit map only")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class BenchPreset:
    """Sizes of one benchmark run (per seed)."""

    sim_preset: str
    """Simulator preset of the sites (one per seed)."""
    build_preset: str
    """Build preset of the implicit map (``lamp_core.build.BUILD_PRESETS``)."""
    queries_per_object: int = 2
    """Query phrasings asked per object."""
    starts: int = 3
    """Start poses each present-target query is asked from."""
    absent_starts: int = 1
    """Start poses each absent-target query is asked from."""
    grid_dense_cell_m: float = 0.5
    """Cell of the dense grid baseline (m)."""
    grid_range_m: float = 20.0
    """Splat range of the grid baselines (m)."""
    grid_sizes_m: tuple[float, ...] = (1.0, 2.0, 4.0)
    """Extra grid cell sizes for the success-against-memory plot (the ``sizes`` table)."""
    figures: int = 3
    """Top-down figures (queries of the first seed)."""
    bootstrap: int = 2000
    """Bootstrap resamples of the 95% intervals."""
    groups: tuple[str, ...] = GROUPS
    """Tables to run."""
    retrain_seeds: int | None = None
    """Rows that retrain the field (prior, field size) run on the first this many seeds only
    (None: every seed); the others reuse one training per seed."""
    object_grid: bool = True
    """Run the grid rows that splat the per-object observations (:data:`OBJECT_GRID`)."""
    vocabulary: str = "tuning"
    """Query phrasings of the sites (``lamp_core.sim.vocabulary``): ``tuning`` (the catalogue's) or
    ``heldout`` (other words for the same categories, plus new categories the sites place)."""

    def __post_init__(self) -> None:
        require_int(self, "queries_per_object", "starts", "absent_starts", "bootstrap")
        require(all(g in GROUPS for g in self.groups), "BenchPreset", "groups", self.groups,
                f"must be a subset of {GROUPS}")
        require_int(self, "retrain_seeds", optional=True)
        require(self.vocabulary in ("tuning", "heldout"), "BenchPreset", "vocabulary", self.vocabulary,
                "must be tuning or heldout")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


BENCH_PRESETS: dict[str, BenchPreset] = {name: BenchPreset(sim_preset=name, build_preset=name, **f)
                                         for name, f in preset_fields("bench").items()}
"""The benchmark presets (``lamp_core.presets``): each runs on its own simulated sites and build."""


SAMPLERS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("RN", {"method": "random_node"}),
    ("RDN", {"method": "random_degree"}),
    ("RW", {"method": "random_walk"}),
    ("FF", {"method": "forest_fire"}),
    ("S_vc only", {"method": "lamp", "weights": (1.0, 0.0, 0.0)}),
    ("+ S_u", {"method": "lamp", "weights": (1.0, 1.0, 0.0)}),
    ("+ S_ss", {"method": "lamp", "weights": (1.0, 0.0, 0.5)}),
    ("all three", {"method": "lamp", "weights": (1.0, 1.0, 0.5)}),
)
"""The paper's node-selection study: four graph samplers and the LAMP score's ablations."""


OBJECT_GRID = "Grid (per-object, depth)"
"""Label of the grid rows that splat the capture's per-object observations at their ranges."""
OBSERVE = {"observe": "objects"}
"""A grid row's ``baseline`` entry for the per-object observations (default ``"image"``)."""
HEADLINE = "Implicit: field + keyframe memory (this project's default; a hybrid: keyframes are stored raw embeddings)"
"""The headline row's label: what this project's default map adds beyond the paper's."""
PAPER_LAMP = "Implicit: LAMP as in the paper (field only, nodes store poses; sampled search + Adam)"
"""The paper's LAMP as its own row."""
FIELD_ONLY = "Implicit: field only (the default without its keyframe memory: this project's coarse stage on the field)"
"""The default map's field alone (graph, traversal and site atoms kept, no keyframe memory; the default
planner): the same configuration as the coarse table's "without the keyframe memory" row, so both
labels are one measurement."""


PAPER_PLANNER: dict[str, Any] = {"keyframes": False, "edge_support_m": 0.0, "coarse_headings": 1, "fine": True,
                                 "refine_steps": 15, "approach_m": 0.0}
"""The paper's LAMP row's planner: the field at the stored node poses, its fine stage (the sampled
search, then 15 Adam steps at the default lr 0.03 and λ 5 /m), the refined viewing pose as the goal."""
PAPER_SWEEP: tuple[tuple[int, float], ...] = ((15, 0.03), (15, 0.1), (60, 0.1), (60, 0.3))
"""(Adam steps, learning rate) of the paper's fine-stage sweep (the ``paper`` table): at most
about steps x lr metres of travel (Adam's steps are near lr), 0.45 m to 18 m."""
PAPER_LAMBDAS: tuple[float, ...] = (0.0, 5.0)
"""λ (per metre of offset) of the paper's fine-stage sweep: free (0) and the paper's 5; one more row
at 0.02 /m (60 steps, lr 0.1) sits between them."""


def default_variants(preset: BenchPreset) -> list[Variant]:
    """Every row of the report (see the module docstring to add one)."""
    from ..build import BuildConfig
    from ..field import FIELD_PRESETS

    V = Variant
    dense = preset.grid_dense_cell_m
    out = [
        V("Grid sparse (memory-matched)", "main", "grid", baseline={"cell_m": "memory"}),
        V("Node sparse (memory-matched, LAMP nodes)", "main", "node", baseline={"nodes": "memory", "select": "lamp"}),
        V("Node sparse (memory-matched, random nodes)", "main", "node",
          baseline={"nodes": "memory", "select": "random_node"}),
        V("Node sparse (same nodes as implicit)", "main", "node", baseline={"nodes": "count"}),
        V(HEADLINE, "main", "implicit"),
        # The paper's LAMP: nodes store poses only (no keyframe memory, no site atoms, no edge support
        # points, the stored heading only); its fine stage: sampled local search, then 15 Adam steps on
        # sim − λ·dist; the goal is the refined viewing pose (no approach step).
        V(PAPER_LAMP, "main", "implicit", without=("keyframes", "atoms"), planner=dict(PAPER_PLANNER)),
        V(FIELD_ONLY, "main", "implicit", planner={"keyframes": False}, without=("keyframes",)),
        V(f"Grid dense ({dense:g} m)", "main", "grid", baseline={"cell_m": dense}),
        V("Node dense (every capture pose)", "main", "node", baseline={"nodes": "dense"}),
    ]
    if preset.object_grid:  # the grid that localises: per-object observations splatted at their ranges
        out += [V(f"{OBJECT_GRID} sparse (memory-matched)", "main", "grid", baseline={"cell_m": "memory", **OBSERVE}),
                V(f"{OBJECT_GRID} dense ({dense:g} m)", "main", "grid", baseline={"cell_m": dense, **OBSERVE})]
    out += [V(f"Grid ({c:g} m)", "sizes", "grid", baseline={"cell_m": float(c)}) for c in preset.grid_sizes_m]
    if preset.object_grid:
        out += [V(f"{OBJECT_GRID} ({c:g} m)", "sizes", "grid", baseline={"cell_m": float(c), **OBSERVE})
                for c in preset.grid_sizes_m]
    out += [V(f"Node sparse ({f:g} of the keyframes, random)", "sizes", "node",
              baseline={"nodes": "fraction", "fraction": f, "select": "random_node"}) for f in (0.25, 0.5)]
    out += [V("Node dense, goal at the stored pose (no approach step)", "sizes", "node",
              baseline={"nodes": "dense", "approach_m": 0.0})]
    # The accounting before the precision was matched: fp32 vectors, so fewer nodes in the same bytes.
    out += [V("Node sparse (memory-matched, random nodes, fp32 vectors)", "sizes", "node",
              baseline={"nodes": "memory", "select": "random_node", "precision": "fp32"})]
    k = BuildConfig.preset(preset.build_preset).sampling.n_nodes
    if k:
        out += [V(f"Implicit (x{r:g} nodes)", "sizes", "implicit", sampling={"n_nodes": int(k * r)}) for r in (0.5, 2)]
    for name, s in SAMPLERS:
        out.append(V(name, "samplers", "implicit", sampling=dict(s)))
        out.append(V(name, "samplers", "node", sampling=dict(s), baseline={"nodes": "count"}))
    out += [
        V("paper: nodes only", "coarse", "implicit", planner={"coarse_headings": 1, "edge_support_m": 0.0}),
        V("+ rig headings", "coarse", "implicit", planner={"edge_support_m": 0.0}),
        V("+ edge support points", "coarse", "implicit"),
        V("without the keyframe memory", "coarse", "implicit", planner={"keyframes": False}, without=("keyframes",)),
        V("+ splat region (2 m cells, 10 m)", "coarse", "implicit",
          planner={"coarse_splat_cell_m": 2.0, "coarse_splat_range_m": 10.0}),
        V("coarse pose (no approach step, no field search)", "fine", "implicit", planner={"approach_m": 0.0}),
        V("approach 2 m, field search off (default)", "fine", "implicit", planner={"fine": False}),
        V("fine: sampled local search only", "fine", "implicit", planner={"fine": True, "refine_steps": 0}),
    ]
    # The paper's fine stage on the paper's LAMP row: the sampled search alone, then Adam on
    # sim − λ·dist over steps x learning rate x λ (15 steps at lr 0.03 cap travel near 0.45 m
    # whatever λ is, so λ alone shows nothing).
    out += [V("paper's LAMP, sampled search only (0 Adam steps)", "paper", "implicit",
              without=("keyframes", "atoms"), planner={**PAPER_PLANNER, "refine_steps": 0})]
    out += [V(f"paper's LAMP, Adam {n} steps, lr {lr:g}, λ {lam:g} /m", "paper", "implicit",
              without=("keyframes", "atoms"),
              planner={**PAPER_PLANNER, "refine_steps": n, "refine_lr": lr, "lambda_dist": lam})
            for n, lr in PAPER_SWEEP for lam in PAPER_LAMBDAS]
    out += [V("paper's LAMP, Adam 60 steps, lr 0.1, λ 0.02 /m", "paper", "implicit", without=("keyframes", "atoms"),
              planner={**PAPER_PLANNER, "refine_steps": 60, "refine_lr": 0.1, "lambda_dist": 0.02})]
    out += [V("rare-view weighting 1.0", "prior", "implicit", build={"rare_view_weight": 1.0})]
    out += [
        V("prior on κ/d (default)", "prior", "implicit", build={"prior_scaling": "kappa_over_d"}),
        V("prior on κ (paper)", "prior", "implicit", build={"prior_scaling": "kappa"}),
        V("no prior", "prior", "implicit", build={"prior_scaling": "none"}),
    ]
    out += [V(f"field preset {p}", "field", "implicit", build={"field_preset": p}) for p in FIELD_PRESETS]
    return [v for v in out if v.group in preset.groups]


def load_variants(path: str | Path) -> list[Variant]:
    """Rows from a JSON file holding a list of :class:`Variant` objects (``name``, ``group``,
    ``kind`` and any of ``planner``, ``build``, ``sampling``, ``baseline``)."""
    from ..errors import ConfigError

    try:
        items = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot read variants: {e}", pointer="extra_variants") from None
    if not isinstance(items, list):
        raise ConfigError(f"{path}: expected a JSON list of variants", pointer="extra_variants")
    out = []
    for i, it in enumerate(items):
        if not isinstance(it, dict):
            raise ConfigError(f"{path}: entry {i} is not an object", pointer=f"extra_variants/{i}")
        unknown = sorted(set(it) - set(Variant.__dataclass_fields__))
        if unknown:
            raise ConfigError(f"{path}: entry {i} has unknown field(s) {unknown}", pointer=f"extra_variants/{i}")
        try:
            out.append(Variant(**it))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{path}: entry {i}: {e}", pointer=f"extra_variants/{i}") from None
    return out


def canonical(d: dict[str, Any]) -> str:
    """A stable string of an override dict (tuples and lists alike)."""
    return json.dumps(d, sort_keys=True, default=list)
