"""Merging a new drive into a map's sampled graph (:func:`merge_graph`, used by :mod:`lamp_core.update`).

The map keeps its sampled graph ``G`` (nodes are camera poses, edges the driven polylines between
them), not the capture that made it. The new drive's full graph ``H`` is built as a build would
(:func:`lamp_core.graph.build_graph`, the map's own ``GraphConfig``). Then:

* **Where the drives meet**: a node of ``H`` within ``join_radius_m`` of a node of ``G`` gets a
  straight *join* edge to it (the nearest ``H`` node per ``G`` node); a node of ``H`` within the
  radius of a point of a ``G`` edge's polyline (the nearest per edge) gets two, one to each end of
  that edge, along the old polyline from the meeting point. A join's straight hop is at most
  ``join_radius_m`` long (the assumption of the build's revisit links: no wall is thinner than
  that); with a floor plan a hop whose cells are occupied is not joined. A drive with no join is
  refused (``UPDATE_DRIVE_DISJOINT``): it never meets the map.
  Meetings are looked for on the graph (nodes and edge polylines), not on the traversal's tails
  past the last kept node (a tail has no edge to join to).
* **New ground**: the nodes of ``H`` farther than ``new_ground_m`` from everything ``G`` holds (its
  nodes, its polylines, the map's traversal). The merged graph keeps every node of ``G`` and the
  best of these by the LAMP score of the updated field (:func:`lamp_core.sampling.compute_scores`),
  as many as the map's own density gives (nodes per capture pose) for the new drive's poses on new
  ground.
* The union of ``G``, ``H`` and the joins is contracted onto the kept nodes
  (:func:`lamp_core.sampling.contract_graph`): every edge is a driven polyline (or a join's hop), old
  nodes keep their indices, new ones follow. Parts of ``H`` no join reaches are left out (counted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .config import require
from .errors import LampError
from .graph import GraphConfig, TopoGraph, build_graph
from .sampling import SamplingConfig, compute_scores, contract_graph


class UpdateError(LampError, ValueError):
    """An update that cannot be applied to this map (the code says why)."""

    code = "BAD_UPDATE"


@dataclass(frozen=True)
class MergeConfig:
    """How a new drive joins a map's graph."""

    join_radius_m: float = 3.0
    """Nodes of the two drives closer than this (m) are joined (half a road's width on the simulated
    sites: a robot driving the same road in the other lane still meets the map)."""
    new_ground_m: float = 6.0
    """A node of the new drive farther than this (m) from the map's graph and traversal is on new ground."""

    def __post_init__(self) -> None:
        for f in ("join_radius_m", "new_ground_m"):
            v = getattr(self, f)
            require(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, "MergeConfig", f, v,
                    "must be a finite number > 0")


def _hop_free(a: np.ndarray, b: np.ndarray, plan) -> bool:
    """Whether the straight hop ``a -> b`` (xy) crosses no occupied cell of ``plan`` (None: no plan)."""
    if plan is None:
        return True
    n = max(2, int(np.ceil(np.linalg.norm(b[:2] - a[:2]) / (0.5 * plan.resolution))) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = a[None, :2] * (1 - t) + b[None, :2] * t
    row, col, inside = plan.world_to_cell(pts)
    occ = plan.occupied_mask()[row, col] & inside
    return not bool(occ.any())


def merge_graph(old: TopoGraph, new_poses: np.ndarray, new_steps: np.ndarray, graph_cfg: GraphConfig,
                field, sampling: SamplingConfig, *, density: float, cfg: MergeConfig | None = None,
                traversal: np.ndarray | None = None, floorplan=None, row_offset: int = 0,
                step_offset: int = 0, check_only: bool = False) -> tuple[TopoGraph | None, dict[str, Any]]:
    """The map's graph ``old`` with the drive ``new_poses [M, 7]`` / ``new_steps [M]`` merged in
    (see the module docstring); ``density``: nodes kept per capture pose on new ground. Returns the
    merged graph and a report. Node ``source_index``/``step`` of the new drive are offset by
    ``row_offset``/``step_offset`` (they index the new capture after the old one). ``check_only``:
    stop once the joins are found (``(None, {"joins": n})``; refuses as the merge would)."""
    cfg = cfg or MergeConfig()
    full = build_graph(new_poses, new_steps, graph_cfg)
    no, nf = old.num_nodes, full.num_nodes
    old_pts, _ = old.flat_polylines()
    geo = [old.positions, old_pts]
    if traversal is not None and len(traversal):
        geo.append(np.asarray(traversal, dtype=np.float64).reshape(-1, 3))
    geo_tree = cKDTree(np.concatenate(geo, 0)[:, :2])
    d_geo = geo_tree.query(full.positions[:, :2])[0]  # [nf]
    new_ground = d_geo > cfg.new_ground_m
    full_tree = cKDTree(full.positions[:, :2])

    edges: list[tuple[int, int]] = []
    polys: list[np.ndarray] = []
    refused_by_plan = 0
    # Node joins: each old node to its nearest new node within the radius.
    d, j = full_tree.query(old.positions[:, :2], distance_upper_bound=cfg.join_radius_m)
    for i in np.flatnonzero(np.isfinite(d)).tolist():
        a, b = old.positions[i], full.positions[int(j[i])]
        if not _hop_free(a, b, floorplan):
            refused_by_plan += 1
            continue
        edges.append((i, no + int(j[i])))
        polys.append(np.stack([a, b]))
    node_joins = len(edges)
    # Edge joins: the nearest (polyline point, new node) pair of each old edge within the radius.
    if old.num_edges:
        pts, off = old.flat_polylines()
        dp, jp = full_tree.query(pts[:, :2], distance_upper_bound=cfg.join_radius_m)
        edge_of = np.repeat(np.arange(old.num_edges), np.diff(off))
        for e in np.unique(edge_of[np.isfinite(dp)]).tolist():
            lo, hi = int(off[e]), int(off[e + 1])
            k = lo + int(np.argmin(dp[lo:hi]))
            if k in (lo, hi - 1):
                continue  # at an end node: a node join covers it
            n_id = int(jp[k])
            p_new = full.positions[n_id]
            if not _hop_free(pts[k], p_new, floorplan):
                refused_by_plan += 1
                continue
            u, v = (int(x) for x in old.edges[e])
            hop = p_new[None, :]
            edges.append((u, no + n_id))
            polys.append(np.concatenate([pts[lo:k + 1], hop]))  # u ... meeting point, new node
            edges.append((v, no + n_id))
            polys.append(np.concatenate([pts[k:hi][::-1], hop]))
    if not edges:
        raise UpdateError(
            f"the new drive never meets the map's graph: its nearest pose is {float(d_geo.min()):.1f} m from "
            f"the graph and traversal, more than join_radius_m = {cfg.join_radius_m} m"
            + (f" ({refused_by_plan} meeting points cross occupied cells of the floor plan)" if refused_by_plan else ""),
            code="UPDATE_DRIVE_DISJOINT")
    if check_only:
        return None, {"joins": len(edges)}

    # The union graph: old nodes, then the new drive's; old edges, new edges, joins.
    poses = np.concatenate([old.poses, full.poses])
    src = np.concatenate([old.source_index, full.source_index + row_offset])
    step = None
    if old.step is not None and full.step is not None:
        step = np.concatenate([old.step, full.step + step_offset])
    ue = [old.edges, full.edges + no]
    upolys = list(old.polylines) + list(full.polylines)
    for (a, b), p in zip(edges, polys):
        ue.append(np.array([[a, b]]))
        upolys.append(p)
    all_e = np.concatenate(ue, 0)
    # one edge per pair (u < v), the shortest; polylines oriented u -> v
    lens = np.array([float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in upolys])
    flip = all_e[:, 0] > all_e[:, 1]
    all_e = np.sort(all_e, axis=1)
    upolys = [p[::-1].copy() if f else p for p, f in zip(upolys, flip.tolist())]
    key = all_e[:, 0] * (no + nf) + all_e[:, 1]
    order = np.lexsort((lens, key))
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    pick = order[first & (all_e[order, 0] != all_e[order, 1])]
    scores_old = old.scores
    scores_new = compute_scores(full, field, sampling) if field is not None else {}
    names = sorted(set(scores_old) & set(scores_new))
    scores = {k: np.concatenate([scores_old[k], scores_new[k]]) for k in names}
    union = TopoGraph(poses=poses, source_index=src, edges=all_e[pick], lengths=lens[pick],
                      polylines=[upolys[i] for i in pick.tolist()], scores=scores, step=step)

    count, label = union.components()
    joined = np.isin(label, np.unique(label[:no]))
    cand = np.flatnonzero(new_ground & joined[no:])
    want = int(round(density * int(new_ground.sum()) / max(full.num_nodes / max(len(new_poses), 1), 1e-9)))
    want = int(min(max(want, 0), len(cand)))
    if want and "total" in scores_new:
        best = cand[np.argsort(-scores_new["total"][cand], kind="stable")[:want]]
    else:
        best = cand[:want]
    keep = np.concatenate([np.arange(no), no + np.sort(best)])
    merged = contract_graph(union.subgraph(np.flatnonzero(joined)) if not joined.all() else union,
                            _renumber(keep, joined), scores)
    report = {"new_drive_nodes": nf, "new_ground_nodes": int(new_ground.sum()), "added_nodes": int(want),
              "node_joins": node_joins, "edge_joins": (len(edges) - node_joins) // 2,
              "joins_refused_by_floorplan": refused_by_plan, "unjoined_new_nodes": int((~joined[no:]).sum()),
              "join_radius_m": cfg.join_radius_m, "new_ground_m": cfg.new_ground_m,
              "nodes": merged.num_nodes, "edges": merged.num_edges, "connected": merged.is_connected()}
    return merged, report


def _renumber(keep: np.ndarray, joined: np.ndarray) -> np.ndarray:
    """Indices ``keep`` of the union graph in its subgraph on ``joined`` nodes."""
    if joined.all():
        return keep
    new = np.cumsum(joined) - 1
    return new[keep]
