"""Query-time settings of the planner (the code's defaults, overridable per query; a bundle holds
data only): :class:`PlannerConfig`."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from .config import require, require_nonneg, require_positive
from .errors import QueryError


@dataclass(frozen=True)
class PlannerConfig:
    lambda_dist: float = 5.0
    """Weight of the distance penalty in the fine stage (paper: 5), per metre of offset from
    ``x_best``. (Per unit of normalised position — 170 m on the campus site — the
    refinement wandered to extrapolated poses: campus success fell from 46% to 34%.)"""
    n_candidates: int = 96
    """Candidate poses sampled around the coarse goal node in the fine stage."""
    candidate_radius_m: float = 4.0
    """Radius (m) around the coarse goal node in which candidates are sampled."""
    candidate_yaws: int | None = None
    """Candidate headings per sampled position: the coarse goal's heading turned by multiples
    of 2π/candidate_yaws; None turns it by the rig's heading offsets (see ``coarse_headings``)."""
    refine_top: int = 2
    """How many of the best candidates are refined by Adam (in one batch)."""
    refine_steps: int = 0
    """Adam steps of the fine stage after the sampled local search (the paper's gradient ascent on
    ``sim − λ·dist``). Default 0: measured on the small site (seed 0, tuning), 15 steps at lr 0.03
    moved the pose ≤ 1.5 cm and changed no success, yet took 24 of 28 ms; the sampled candidates
    alone gave the whole gain (large objects 60% → 70%) in 4 ms. See benchmarks/results/fine_stage_*."""
    refine_lr: float = 0.03
    """Adam learning rate (metres for the position offset, radians for the yaw offset)."""
    max_offset_from_visited_m: float = 2.0
    """The refined and the approached goal are kept within this distance of a position the robot visited."""
    approach_m: float = 2.0
    """The fine stage's last step (runs with ``fine`` on or off): the goal moves this far (m, on the
    floor plane) along its camera's optical axis, towards what that camera sees best, and stays
    within ``max_offset_from_visited_m`` of a visited position. The pose that scored best is where
    the target is seen from, not where it is; the target lies ahead of it. (The grid baselines go
    the same 2 m from their route's end towards their best cell.) 0: the goal is the viewing pose.
    Measured on the tuning seed (campus seed 0, benchmarks/results/approach_campus_seed0.md):
    median goal distance on successes, large 5.38 → 3.42 m, small 4.90 → 2.99 m, success unchanged;
    letting the field choose how far along the ray (best cosine at 0–3 m) gave only 4.67 / 4.06 m:
    it extrapolates off the driven line."""
    top_k: int = 5
    """Number of candidate goals returned (distinct places, see ``candidate_separation_m``)."""
    candidate_separation_m: float = 3.0
    """Top-k candidate goals are at least this far apart (non-maximum suppression)."""
    fine: bool = False
    """Run the field search of the fine stage (sampled local search around the coarse goal, then
    ``refine_steps`` of Adam); when False the viewing pose is the coarse stage's best pose (a node,
    edge support point or keyframe at a rig heading). Either way ``approach_m`` follows. Off by default: on the tuning seed it gained no success and no consistent goal
    distance (campus: SR easy 62.5% → 60%, hard 30% → 27.5%, median GDist easy +4%, hard −5%;
    small with the grid field: easy 65% → 60%), at 5–20× the query time; see
    benchmarks/results/tune_small_seed0.md and tune_campus_seed0.md."""
    fine_places: int = 1
    """How many of the best distinct coarse places (the top-k candidates, best first) the fine stage
    searches around; the best refined pose over all of them wins and the route goes to its place."""
    found_threshold: float = 0.5
    """``found`` is ``confidence >= found_threshold`` ("not on this map" below it); per query."""
    fine_path_points: int = 6
    """Poses in the fine path from the coarse goal node to the refined goal."""
    seed: int = 0
    """Seed of candidate sampling (queries are deterministic)."""
    edge_support_m: float = 2.0
    """The coarse stage also scores the field at points this far apart along every traversed
    edge polyline (positions the robot drove between nodes, already in the bundle), so a goal
    between sparse nodes is found; 0 scores the nodes only, as in the paper. Fixed at load."""
    coarse_headings: int | None = None
    """The coarse stage evaluates the field at every node turned to several headings about
    world z (the node's own first) and scores the node by the best: the field can look where
    the node's camera did not. None (default) uses the capture rig's heading offsets recorded
    in the bundle (four cameras 90° apart: 0, 90, 180, 270°), so that only headings a camera
    really looked along are asked: measured on the campus site, 8 evenly spaced headings (45°
    apart, half of them never seen) dropped coarse success from 15% to 5%. An integer forces
    that many evenly spaced headings; 1 uses the node poses as stored. Fixed at load (cached)."""

    coarse_sketch_dims: int = 32
    """How the coarse stage holds the field's outputs at its poses (``lamp_core.coarse_index``):
    0 keeps them exact (float32, ``d × 4`` bytes a pose: 197 MB on a 32,000-node city); ``r > 0`` keeps
    an int8 sketch on an ``r``-dimensional basis (``r + 8`` bytes a pose), scanned in full, whose best
    rows are re-ranked with the exact field so that the goal pose and the top-k are the exact form's.
    Fixed at load (cached beside the bundle)."""

    coarse_splat_cell_m: float = 0.0
    """Cell (m) of a grid onto which the field's outputs at every coarse pose (nodes × headings, edge
    support points) are splatted at load time, each over the cells in its view up to
    ``coarse_splat_range_m`` (mean embedding per cell, as the grid baseline does with capture
    embeddings; no occlusion: the bundle holds no buildings). A query then looks where its best
    cell is and takes the best coarse pose within ``coarse_splat_range_m`` of it, instead of the
    best pose anywhere: a pose that sees the target from afar no longer wins. 0: off. Fixed at load."""
    coarse_splat_range_m: float = 10.0
    """Splat range (m) and radius around the best cell in which the goal pose is chosen."""
    keyframes: bool = True
    """Score the bundle's keyframe memory (the capture poses the field fits worst, with their own
    embeddings; ``lamp_core.keyframes``) beside the field in the coarse stage, when it has one."""
    keyframe_margin: float = 0.0
    """A keyframe becomes the goal when its embedding's cosine to the goal exceeds the field's best
    coarse score by more than this."""

    def __post_init__(self) -> None:
        require_nonneg(self, "lambda_dist", "max_offset_from_visited_m", "candidate_separation_m",
                       "edge_support_m", "coarse_splat_cell_m", "approach_m")
        require_positive(self, "coarse_splat_range_m")
        require_positive(self, "candidate_radius_m", "refine_lr")
        require(isinstance(self.found_threshold, (int, float)) and 0.0 <= self.found_threshold <= 1.0,
                "PlannerConfig", "found_threshold", self.found_threshold, "must be a number in [0, 1]")
        for f in ("n_candidates", "refine_top", "top_k", "fine_path_points", "fine_places"):
            v = getattr(self, f)
            require(isinstance(v, int) and v >= 1, "PlannerConfig", f, v, "must be an integer >= 1")
        require(isinstance(self.coarse_sketch_dims, int) and self.coarse_sketch_dims >= 0, "PlannerConfig",
                "coarse_sketch_dims", self.coarse_sketch_dims, "must be an integer >= 0")
        for f in ("candidate_yaws", "coarse_headings"):
            v = getattr(self, f)
            require(v is None or (isinstance(v, int) and v >= 1), "PlannerConfig", f, v,
                    "must be None or an integer >= 1")
        require(isinstance(self.refine_steps, int) and self.refine_steps >= 0, "PlannerConfig",
                "refine_steps", self.refine_steps, "must be an integer >= 0")

    def replace(self, **kw) -> "PlannerConfig":
        d = asdict(self)
        unknown = set(kw) - set(d)
        if unknown:
            raise QueryError(f"unknown planner option(s) {sorted(unknown)}", code="BAD_OPTIONS")
        d.update({k: v for k, v in kw.items() if v is not None})
        return PlannerConfig(**d)
