"""The vMF mixture head (lamp_core.mixture, FieldConfig.components): likelihood, gradients, a planted
small component, the mixture-aware coarse stage and the field's format."""

from __future__ import annotations

import json
from dataclasses import replace

import mpmath
import numpy as np
import pytest
import torch

from lamp_core import mixture, vmf
from lamp_core.errors import BundleError
from lamp_core.field import FIELD_ARCH, MIXTURE_ARCH, LanguageField, field_preset, load_field, save_field
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.planner import Planner, PlannerConfig
from lamp_core.train import TRAIN_PRESETS, train_field
from sites import grid_graph

F64 = torch.float64


def _brute_force_nll(mu: np.ndarray, kappa: np.ndarray, w: np.ndarray, z: np.ndarray) -> float:
    """−log Σ_c w_c C_d(κ_c) exp(κ_c μ_cᵀz), every term in mpmath (50 digits)."""
    mpmath.mp.dps = 50
    d = len(z)
    v = mpmath.mpf(d) / 2 - 1
    total = mpmath.mpf(0)
    for m, k, wc in zip(mu, kappa, w):
        k = mpmath.mpf(float(k))
        log_c = v * mpmath.log(k) - mpmath.mpf(d) / 2 * mpmath.log(2 * mpmath.pi) - mpmath.log(mpmath.besseli(v, k))
        total += mpmath.mpf(float(wc)) * mpmath.exp(log_c + k * mpmath.mpf(float(np.dot(m, z))))
    return float(-mpmath.log(total))


@pytest.mark.parametrize("d,tol", [(32, 1e-7), (384, 1e-9)])  # the Debye expansion: ~3e-8 at d = 32
def test_mixture_nll_matches_brute_force_sum(d, tol):
    rng = np.random.default_rng(0)
    n, c = 5, 3
    mu = rng.standard_normal((n, c, d))
    mu /= np.linalg.norm(mu, axis=-1, keepdims=True)
    z = rng.standard_normal((n, d))
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    z[0] = 0.9 * mu[0, 1] + 0.1 * z[0]  # one sample near a minor component
    z[0] /= np.linalg.norm(z[0])
    kappa = np.array([[0.5, 40.0, 300.0], [1e3, 5.0, 2e4], [50.0, 50.0, 50.0], [1e-3, 1e4, 7.0], [200.0, 1.0, 1e5]])
    logits = rng.standard_normal((n, c))
    log_w = torch.log_softmax(torch.tensor(logits, dtype=F64), 1)
    got = mixture.mixture_nll(torch.tensor(mu), torch.tensor(kappa), log_w, torch.tensor(z))
    for i in range(n):
        want = _brute_force_nll(mu[i], kappa[i], np.exp(log_w[i].numpy()), z[i])
        assert float(got[i]) == pytest.approx(want, rel=1e-12, abs=tol)


def test_one_component_mixture_is_the_vmf_nll():
    torch.manual_seed(0)
    mu, z = torch.randn(6, 64, dtype=F64), torch.randn(6, 64, dtype=F64)
    k = torch.tensor([0.1, 3.0, 64.0, 500.0, 5e3, 1e5], dtype=F64)
    got = mixture.mixture_nll(mu[:, None], k[:, None], torch.zeros(6, 1, dtype=F64), z)
    assert torch.allclose(got, vmf.nll(mu, k, z), rtol=1e-14, atol=1e-10)


def test_mixture_nll_gradcheck_float64():
    torch.manual_seed(1)
    n, c, d = 3, 2, 32
    mu = torch.randn(n, c, d, dtype=F64, requires_grad=True)
    ell = torch.tensor([[0.0, 3.0], [5.0, -2.0], [8.0, 1.0]], dtype=F64, requires_grad=True)
    logits = torch.randn(n, c, dtype=F64, requires_grad=True)
    z = torch.randn(n, d, dtype=F64, requires_grad=True)

    def fn(mu, ell, logits, z):
        return mixture.mixture_nll(mu, torch.exp(ell), torch.log_softmax(logits, 1), z)

    assert torch.autograd.gradcheck(fn, (mu, ell, logits, z), eps=1e-6, atol=1e-5, rtol=1e-5)
    assert torch.autograd.gradgradcheck(fn, (mu, ell, logits, z), eps=1e-6, atol=1e-5, rtol=1e-5)


def test_responsibilities_pick_the_component_that_explains_z():
    d = 64
    mu = torch.nn.functional.normalize(torch.randn(1, 2, d, dtype=F64), dim=-1)
    r = mixture.responsibilities(mu, torch.tensor([[500.0, 500.0]], dtype=F64),
                                 torch.log(torch.tensor([[0.9, 0.1]], dtype=F64)), mu[:, 1])
    assert float(r[0, 1]) > 0.99 and float(r.sum()) == pytest.approx(1.0)


def test_scoring_directions_drop_unused_components():
    mu = np.eye(4, dtype=np.float32)[None, :3]  # [1, 3, 4]: components e0, e1, e2
    w = np.array([[0.3, 0.65, 0.05]])
    out = mixture.scoring_directions(mu, w, 0.1)
    assert np.array_equal(out[0, 0], mu[0, 0]) and np.array_equal(out[0, 1], mu[0, 1])
    assert np.array_equal(out[0, 2], mu[0, 1])  # below the weight: the dominant one in its place
    z = np.eye(4, dtype=np.float32)[:, 2]  # only the dropped component matched it
    assert float(mixture.best_component_scores(out, z)[0]) == 0.0
    assert float(mixture.best_component_scores(mu, z)[0]) == 1.0
    Z = np.eye(4, dtype=np.float32)[:, :2]  # [d, B]
    assert mixture.best_component_scores(out[None], Z).shape == (1, 1, 2)


def _planted_site(n: int = 2400, d: int = 64, share: float = 0.25, seed: int = 0):
    """Poses over a 20 m square: a large thing A seen everywhere; in the corner x, y > 14 m a small
    thing B in ``share`` of the views (a camera there sees one or the other)."""
    rng = np.random.default_rng(seed)
    pos = np.concatenate([rng.uniform(0, 20, (n, 2)), np.full((n, 1), 1.2)], 1)
    poses = np.concatenate([pos, camera_quat_from_yaw(rng.uniform(0, 2 * np.pi, n))], 1)
    a, b = (x / np.linalg.norm(x) for x in rng.standard_normal((2, d)))
    corner = (pos[:, 0] > 14) & (pos[:, 1] > 14)
    small = corner & (rng.random(n) < share)
    z = np.where(small[:, None], b, a) + 0.05 * rng.standard_normal((n, d))
    return poses, z / np.linalg.norm(z, axis=1, keepdims=True), a, b, corner


def test_planted_small_component_is_recovered_by_a_query():
    poses, z, a, b, corner = _planted_site()
    tcfg = replace(TRAIN_PRESETS["tiny"], epochs=30, patience=None)
    fields = {c: train_field(poses, z, field_preset("tiny", 64, components=c), tcfg)[0] for c in (1, 2)}
    probe = poses[corner][:200]
    mu2, _, w2 = fields[2].predict_mixture(probe)
    minor = np.take_along_axis(mu2, w2.argmin(1)[:, None, None], 1)[:, 0]
    assert np.median(minor @ b) > 0.9  # the small thing's direction, as a component of its own
    assert np.median(np.take_along_axis(mu2, w2.argmax(1)[:, None, None], 1)[:, 0] @ a) > 0.9  # beside A's
    mu1, _ = fields[1].predict(probe)
    assert np.median(mu1 @ b) < np.median(minor @ b) - 0.2  # one direction averages it away

    # The coarse stage scores by the best component: the goal lands in the corner.
    g = grid_graph(6, 4.0)  # nodes 4 m apart over the site
    scores = {}
    for c, f in fields.items():
        pl = Planner(f, g, *f.predict(g.poses), PlannerConfig(fine=False, approach_m=0.0))
        pl.set_mixture(0.0)  # every component scores (a minor one's weight is small)
        pl.fine_stage.mixture = c > 1
        res = pl.query(b, g.poses[0])
        scores[c] = res.goal_score
        if c == 2:
            assert res.goal_pose[0] > 14 and res.goal_pose[1] > 14
            assert res.goal_score > 0.9
            # The fine stage scores and refines by the best component too.
            fine = pl.query(b, g.poses[0], PlannerConfig(fine=True, refine_steps=5, approach_m=0.0))
            assert fine.goal_score > 0.9 and fine.goal_pose[0] > 13 and fine.goal_pose[1] > 13
    assert scores[1] < scores[2] - 0.2


def test_field_format_one_component_unchanged_and_mixture_round_trip(tmp_path):
    torch.manual_seed(0)
    one = LanguageField(field_preset("tiny", 32), [0, 0, 0], [5, 5, 1])
    desc = one.describe()
    assert desc["arch"] == FIELD_ARCH and "components" not in desc  # what /2 wrote
    assert not hasattr(one, "weight_head") or one.weight_head is None
    mix = LanguageField(field_preset("tiny", 32, components=3), [0, 0, 0], [5, 5, 1])
    with torch.no_grad():
        mix.weight_head.weight.normal_()  # non-uniform weights
    mdesc = mix.describe()
    assert mdesc["arch"] == MIXTURE_ARCH and mdesc["components"] == 3
    save_field(mix, tmp_path / "f.safetensors", weights_dtype="float32")
    back = load_field(tmp_path / "f.safetensors", json.loads(json.dumps(mdesc)))
    poses = np.array([[1.0, 2.0, 0.5, 0, 0, 0, 1], [-3.0, 1.0, 0.2, 0, 0, 0.6, 0.8]])
    for x, y in zip(mix.eval().predict_mixture(poses), back.predict_mixture(poses)):
        assert x.shape[:2] == (2, 3) and np.allclose(x, y, atol=1e-6)
    mu, k = back.predict(poses)  # the dominant component
    mus, ks, ws = back.predict_mixture(poses)
    top = ws.argmax(1)
    assert np.allclose(mu, mus[np.arange(2), top]) and np.allclose(k, ks[np.arange(2), top])
    assert np.allclose(ws.sum(1), 1.0, atol=1e-6)
    with pytest.raises(BundleError, match="unknown keys"):  # a /2 field has no components
        LanguageField.from_description({**desc, "components": 3})


def test_default_scoring_is_the_dominant_component_without_extra_caches():
    torch.manual_seed(0)
    f = LanguageField(field_preset("tiny", 32, components=2), [10, 10, 1.2], [12, 12, 1]).eval()
    g = grid_graph(4, 4.0)
    pl = Planner(f, g, config=PlannerConfig(fine=False, approach_m=0.0))
    assert mixture.SCORE_MIN_WEIGHT >= 1.0 and pl.heading_mix is None and not pl.fine_stage.mixture
    pl.set_mixture(0.0)
    assert pl.heading_mix.shape[2:] == (2, 32)
