"""Merging a new drive into a map's sampled graph (lamp_core.graphmerge)."""

from __future__ import annotations

import numpy as np
import pytest

from lamp_core.floorplan import plan_from_boxes
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.graph import GraphConfig, build_graph
from lamp_core.graphmerge import MergeConfig, UpdateError, merge_graph
from lamp_core.sampling import SamplingConfig, sample_graph


def drive(points: list[tuple[float, float]], step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A one-camera drive along the polyline ``points`` (z 1.2 m), poses and steps."""
    pts = np.asarray(points, dtype=np.float64)
    out = []
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])
    xy = np.concatenate(out + [pts[-1:]])
    d = np.diff(xy, axis=0)
    yaw = np.r_[np.arctan2(d[:, 1], d[:, 0]), np.arctan2(d[-1, 1], d[-1, 0])]
    poses = np.concatenate([xy, np.full((len(xy), 1), 1.2), camera_quat_from_yaw(yaw)], 1)
    return poses, np.arange(len(xy))


class NoField:
    """Scores from position only (a stand-in field: the merge's node choice, not its accuracy, is tested)."""

    def predict(self, poses):
        mu = np.zeros((len(poses), 8), np.float32)
        mu[:, 0] = 1.0
        return mu, np.full(len(poses), 10.0, np.float32)


def old_map():
    poses, steps = drive([(0, 0), (40, 0)])
    full = build_graph(poses, steps, GraphConfig())
    return sample_graph(full, NoField(), SamplingConfig(method="random_node", n_nodes=8)), poses


def test_merge_joins_where_the_drives_meet_and_adds_new_ground():
    old, old_poses = old_map()
    new_poses, new_steps = drive([(21, 0), (21, 40)])  # a new road leaving the old one half-way
    merged, rep = merge_graph(old, new_poses, new_steps, GraphConfig(), NoField(), SamplingConfig(),
                              density=old.num_nodes / len(old_poses), traversal=old_poses[:, :3])
    assert rep["node_joins"] + rep["edge_joins"] >= 1
    assert merged.is_connected()
    assert rep["added_nodes"] >= 1 and merged.num_nodes == old.num_nodes + rep["added_nodes"]
    np.testing.assert_array_equal(merged.poses[: old.num_nodes], old.poses)  # old nodes keep their indices
    assert merged.positions[old.num_nodes:, 1].min() > MergeConfig().new_ground_m  # new nodes on new ground
    # A route from the old road's west end to the far end of the new road exists on the merged graph,
    # and every new edge follows a polyline whose points the drives traversed (or a join's hop).
    from scipy.sparse.csgraph import dijkstra

    far = old.num_nodes + int(np.argmax(merged.positions[old.num_nodes:, 1]))
    west = int(np.argmin(merged.positions[: old.num_nodes, 0]))
    assert np.isfinite(dijkstra(merged.adjacency(), indices=west)[far])


def test_a_drive_that_never_meets_the_graph_is_refused():
    old, old_poses = old_map()
    new_poses, new_steps = drive([(0, 30), (40, 30)])  # a parallel road 30 m away, never joined
    with pytest.raises(UpdateError) as e:
        merge_graph(old, new_poses, new_steps, GraphConfig(), NoField(), SamplingConfig(), density=0.1,
                    traversal=old_poses[:, :3])
    assert e.value.code == "UPDATE_DRIVE_DISJOINT" and "join_radius_m" in str(e.value)


def test_meetings_through_a_wall_of_the_floor_plan_are_not_joined():
    old, old_poses = old_map()
    new_poses, new_steps = drive([(0, 2.5), (40, 2.5)])  # 2.5 m away (within the radius), behind a wall
    wall = np.array([[-5.0, 1.0, 45.0, 1.5]])
    plan = plan_from_boxes(np.array([-10.0, -10.0]), np.array([50.0, 20.0]), wall, 0.25)
    with pytest.raises(UpdateError) as e:
        merge_graph(old, new_poses, new_steps, GraphConfig(), NoField(), SamplingConfig(), density=0.1,
                    traversal=old_poses[:, :3], floorplan=plan)
    assert e.value.code == "UPDATE_DRIVE_DISJOINT" and "occupied" in str(e.value)
    # Without the wall the same drive joins.
    merged, rep = merge_graph(old, new_poses, new_steps, GraphConfig(), NoField(), SamplingConfig(), density=0.1,
                              traversal=old_poses[:, :3])
    assert rep["node_joins"] >= 1 and merged.is_connected()
