"""The keyframe memory (``lamp_core.keyframes``): worst-fitted poses selected, stored in fp16,
loaded back, scored beside the field by the planner; /1 bundles (none) still load."""

import json

import numpy as np
import pytest

from lamp_core import keyframes as kf
from lamp_core.build import BuildConfig
from lamp_core.bundle import load_bundle, save_bundle
from lamp_core.errors import BundleError, ConfigError
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.keyframes import KEYFRAMES_FILE, field_fit, keyframe_choice_meta, select_keyframes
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


class _StubMixture:
    """A two-component field whose outputs are given: ``predict_mixture`` returns them as they are."""

    def __init__(self, mu, w):
        from types import SimpleNamespace

        self.cfg = SimpleNamespace(components=mu.shape[1])
        self.mu, self.w = mu, w

    def predict_mixture(self, poses, batch_size=16384):
        return self.mu, np.ones(self.w.shape, np.float32), self.w


def test_best_fit_rates_a_mixture_pose_by_any_component_dominant_by_the_scoring_one():
    e = np.eye(4, dtype=np.float32)
    mu = np.stack([np.stack([e[0], e[1]])] * 3)  # every pose: dominant e0, minor e1
    w = np.array([[0.99, 0.01]] * 3, np.float32)
    z = np.stack([e[0], e[1], _unit([1, 0, 1, 0])])  # explained by the dominant, by the minor, by neither
    f = _StubMixture(mu, w)
    dom = field_fit(f, np.zeros((3, 7)), z)
    best = field_fit(f, np.zeros((3, 7)), z, fit="best")
    np.testing.assert_allclose(dom, [1.0, 0.0, 2 ** -0.5], atol=1e-6)
    np.testing.assert_allclose(best, [1.0, 1.0, 2 ** -0.5], atol=1e-6)
    assert select_keyframes(dom, 1).tolist() == [1]  # the minor's view looks worst to the scoring component
    assert select_keyframes(best, 1).tolist() == [2]  # ... but the mixture explains it
    with pytest.raises(ValueError, match="keyframe fit"):
        field_fit(f, np.zeros((3, 7)), z, fit="worst")


def test_spread_skips_near_repeats_and_keeps_the_count():
    rng = np.random.default_rng(0)
    a, b = _unit(rng.normal(size=32)), _unit(rng.normal(size=32))
    # Poses 0-4: one spot (within 1 m), near-identical views; pose 5: 0.5 m away, another view;
    # pose 6: 10 m away, a repeat of pose 0's view; poses 7-9 fit well.
    emb = np.stack([a + 0.01 * rng.normal(size=32) for _ in range(5)] + [b, a] + [_unit(rng.normal(size=32))
                                                                                  for _ in range(3)])
    xy = np.array([[0, 0], [0.2, 0], [0, 0.3], [0.5, 0.5], [0.1, 0.1], [0.5, 0], [10, 0], [20, 0], [30, 0], [40, 0]])
    poses = np.concatenate([xy, np.zeros((10, 5))], 1)
    fit = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.9, 0.95, 0.99])
    assert select_keyframes(fit, 3).tolist() == [0, 1, 2]  # today: the three worst, all one view
    kept = select_keyframes(fit, 3, poses, emb, spread_m=2.0, spread_cos=0.95)
    assert kept.tolist() == [0, 5, 6]  # one of the repeats; another view close by; the same view far away
    # Fewer distinct poses than asked: the skipped fill up, worst first, so the count holds.
    kept = select_keyframes(fit[:5], 3, poses[:5], emb[:5], spread_m=2.0, spread_cos=0.95)
    assert kept.tolist() == [0, 1, 2]
    assert select_keyframes(fit, 3, poses, emb, spread_m=2.0, spread_cos=1.0).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="positions and embeddings"):
        select_keyframes(fit, 3, spread_m=2.0)


def test_build_config_keyframe_choice_is_checked_and_recorded_only_when_not_the_default():
    assert keyframe_choice_meta(BuildConfig()) == {}
    assert keyframe_choice_meta(BuildConfig(keyframe_fit="best", keyframe_spread_m=2.0)) == \
        {"fit": "best", "spread_m": 2.0, "spread_cos": 0.95}
    for bad in ({"keyframe_fit": "worst"}, {"keyframe_spread_m": -1.0}, {"keyframe_spread_m": float("inf")},
                {"keyframe_spread_cos": 1.5}):
        with pytest.raises(ConfigError):
            BuildConfig(**bad)


def test_half_load_gives_the_float32_rows_rounded(tmp_path):
    """``load_keyframes(half=True)`` (a served map) normalises in chunks and rounds to fp16: the same
    values as normalising all rows in float32 and rounding."""
    from safetensors.numpy import save_file

    rng = np.random.default_rng(2)
    emb = rng.normal(size=(kf.LOAD_CHUNK * 2 + 7, 16)).astype(np.float16)
    poses = np.tile([0.0, 0.0, 1.2, 0.0, 0.0, 0.0, 1.0], (len(emb), 1))
    save_file({"poses": poses, "embeddings": emb}, str(tmp_path / "k.safetensors"))
    p32, e32 = kf.load_keyframes(tmp_path / "k.safetensors", 16)
    p16, e16 = kf.load_keyframes(tmp_path / "k.safetensors", 16, half=True)
    assert e32.dtype == np.float32 and e16.dtype == np.float16
    np.testing.assert_array_equal(p16, p32)
    np.testing.assert_array_equal(e16, e32.astype(np.float16))
