"""The keyframe memory (``lamp_core.keyframes``): worst-fitted poses selected, stored in fp16,
loaded back, scored beside the field by the planner; /1 bundles (none) still load."""

import json

import numpy as np
import pytest

from lamp_core.bundle import load_bundle, save_bundle
from lamp_core.errors import BundleError
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.keyframes import KEYFRAMES_FILE, field_fit, select_keyframes
from lamp_core.planner import Planner, PlannerConfig

META = {"site": "toy", "level": "L1", "elevation": 0.0, "encoder": "test:enc", "embedding_dim": 32}
RIG4 = [0.0, np.pi / 2, np.pi, 3 * np.pi / 2]


def _unit(x):
    x = np.asarray(x, dtype=np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_field_fit_is_the_cosine_and_selection_keeps_the_worst(toy_field, toy_graph):
    poses = toy_graph.poses
    mu, _ = toy_field.predict(poses)
    emb = _unit(mu).copy()
    rng = np.random.default_rng(0)
    bad = [3, 17, 30]
    emb[bad] = _unit(rng.normal(size=(3, 32)))  # three poses the field does not explain
    fit = field_fit(toy_field, poses, emb, batch=7)  # batches of 7: the cut between batches is seamless
    np.testing.assert_allclose(fit[[i for i in range(len(poses)) if i not in bad]], 1.0, atol=1e-5)
    assert fit[bad].max() < 0.9
    assert select_keyframes(fit, 3).tolist() == bad
    assert select_keyframes(fit, 0).size == 0 and len(select_keyframes(fit, 10**6)) == len(poses)


def test_keyframes_round_trip_in_fp16_and_old_bundles_load(tmp_path, toy_field, toy_graph):
    rng = np.random.default_rng(1)
    emb = _unit(rng.normal(size=(4, 32)))
    poses = toy_graph.poses[:4]
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph,
                      keyframes=(poses, emb))
    meta = json.loads((out / "bundle.json").read_text())
    assert meta["format"] == "lamp-bundle/3" and meta["parts"][KEYFRAMES_FILE]["role"] == "keyframes"
    assert meta["served_bytes"] == sum((out / f).stat().st_size for f in meta["files"])
    kp, ke = load_bundle(out).keyframes
    np.testing.assert_allclose(kp, poses, atol=1e-5)  # poses in float32
    assert ke.dtype == np.float16 and (ke * emb).sum(1).min() > 0.9998  # held in float16, as stored
    # A bundle of format /1 (no keyframes) loads; an unknown format is refused, naming what to do.
    plain = save_bundle(tmp_path / "p", meta=META, field=toy_field, graph=toy_graph)
    m = json.loads((plain / "bundle.json").read_text())
    (plain / "bundle.json").write_text(json.dumps({**m, "format": "lamp-bundle/1"}))
    assert load_bundle(plain, verify=False).keyframes is None
    (plain / "bundle.json").write_text(json.dumps({**m, "format": "lamp-bundle/9"}))
    with pytest.raises(BundleError, match="upgrade lamp"):
        load_bundle(plain, verify=False)
    # A malformed keyframe file is a bundle error, not a crash.
    from safetensors.numpy import save_file

    save_file({"poses": np.zeros((2, 6), np.float32), "embeddings": np.zeros((2, 32), np.float16)},
              str(out / KEYFRAMES_FILE))
    with pytest.raises(BundleError, match="keyframes"):
        load_bundle(out, verify=False)


def _planner(field, graph, kf, **cfg):
    mu, kappa = field.predict(graph.poses)
    return Planner(field, graph, mu, kappa, PlannerConfig(**cfg), rig_offsets=RIG4, keyframes=kf)


def test_a_keyframe_that_matches_better_is_the_goal_and_the_route_reaches_it(toy_field, toy_graph):
    z = _unit(np.random.default_rng(2).normal(size=32))
    kf_pose = np.concatenate([[9.0, 6.2, 1.2], camera_quat_from_yaw(0.3)])  # beside the edge (8,6)-(10,6)
    kf = (kf_pose[None], z[None].copy())
    start = np.concatenate([[0.0, 0.0, 1.2], camera_quat_from_yaw(0.0)])
    plain = _planner(toy_field, toy_graph, None).query(z, start)
    res = _planner(toy_field, toy_graph, kf).query(z, start)
    assert plain.goal_score < 0.99  # the field alone does not hold this embedding
    assert res.goal_score == pytest.approx(1.0, abs=1e-5) and plain.goal_score < res.goal_score
    # coarse only: the keyframe's own pose, then the approach step along its optical axis
    np.testing.assert_allclose(_planner(toy_field, toy_graph, kf, approach_m=0.0).query(z, start).goal_pose,
                               kf_pose, atol=1e-9)
    np.testing.assert_allclose(res.goal_pose, _planner(toy_field, toy_graph, kf).approach_view(kf_pose, PlannerConfig()),
                               atol=1e-9)
    np.testing.assert_allclose(res.candidates[0].pose, kf_pose, atol=1e-9)
    assert np.linalg.norm(res.coarse_waypoints[-1][:2] - kf_pose[:2]) < 1.5  # the route ends beside it
    # Switched off per query, or outbid by the margin: the field's answer.
    off = _planner(toy_field, toy_graph, kf, keyframes=False).query(z, start)
    np.testing.assert_allclose(off.goal_pose, plain.goal_pose)
    high = _planner(toy_field, toy_graph, kf, keyframe_margin=2.0).query(z, start)
    np.testing.assert_allclose(high.goal_pose, plain.goal_pose)
    # Batched answers equal unbatched ones with keyframes too.
    p = _planner(toy_field, toy_graph, kf)
    z2 = _unit(np.random.default_rng(3).normal(size=32))
    batch = p.query_batch([(z, start, None), (z2, start, None)])
    np.testing.assert_allclose(batch[0].goal_pose, res.goal_pose)
    np.testing.assert_allclose(batch[1].goal_pose, p.query(z2, start).goal_pose)


def test_keyframes_of_the_wrong_shape_are_refused(toy_field, toy_graph):
    with pytest.raises(ValueError, match="keyframes"):
        _planner(toy_field, toy_graph, (np.zeros((2, 7)), np.zeros((2, 16), np.float32)))
