"""train_field on a synthetic smooth field: learns, is reproducible, the prior acts as documented."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from scipy.optimize import brentq

from lamp_core import vmf
from lamp_core.errors import CaptureError, ConfigError
from lamp_core.field import field_preset
from lamp_core.geometry import camera_quat_from_yaw
from lamp_core.train import TRAIN_PRESETS, TrainConfig, TrainReport, hard_view_weights, train_field

D = 32
N = 2000


def smooth_field(n: int, d: int, seed: int = 0, noise: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Poses on a 10 m × 10 m floor, heading uniform; embedding = normalised smooth function
    of (x, y, yaw) projected to d dims, plus isotropic noise. Returns (poses [n, 7], z [n, d])."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 10, (n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    feats = np.stack([np.sin(xy[:, 0] / 2), np.cos(xy[:, 0] / 2), np.sin(xy[:, 1] / 2), np.cos(xy[:, 1] / 2),
                      np.sin(yaw), np.cos(yaw), np.sin((xy[:, 0] + xy[:, 1]) / 3)], axis=1)  # [n, 7]
    w = np.random.default_rng(123).normal(size=(feats.shape[1], d))  # fixed "semantics"
    e = feats @ w + noise * np.sqrt(feats.shape[1]) * rng.normal(size=(n, d))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    poses = np.concatenate([xy, np.full((n, 1), 1.0), camera_quat_from_yaw(yaw)], axis=1)
    return poses, e.astype(np.float32)


BASE = TrainConfig(epochs=40, batch_size=256, lr=5e-3, patience=10, val_fraction=0.2, seed=0)


@pytest.fixture(scope="module")
def data():
    return smooth_field(N, D)


@pytest.fixture(scope="module")
def trained(data):
    poses, z = data
    return train_field(poses, z, field_preset("tiny", D), BASE)


def test_learns_smooth_field_above_mean_embedding_baseline(data, trained):
    poses, z = data
    field, rep = trained
    assert isinstance(rep, TrainReport)
    assert rep.n_train + rep.n_val == N and rep.n_val == 400
    assert 1 <= rep.best_epoch <= rep.epochs_run <= BASE.epochs
    assert not field.training
    # The best held-out epoch's weights are the ones returned (this run overfits after it).
    assert len(rep.val_nll_curve) == rep.epochs_run
    assert rep.val_nll == pytest.approx(min(rep.val_nll_curve), rel=1e-6)
    assert rep.val_nll_curve[rep.best_epoch - 1] == min(rep.val_nll_curve)
    assert rep.stopped_early and rep.best_epoch < rep.epochs_run and rep.val_nll_curve[-1] > rep.val_nll
    # Baseline: predict the normalised mean embedding everywhere.
    mean = z.mean(0)
    baseline = float((z @ (mean / np.linalg.norm(mean))).mean())
    assert rep.val_mean_cos > baseline + 0.3 and rep.val_mean_cos > 0.8, (rep.val_mean_cos, baseline)
    # A fit better than the uniform distribution (NLL = −log C_d(0)) and than the init (κ = d).
    uniform = -float(vmf.log_normalizer(torch.tensor(0.0, dtype=torch.float64), D))
    assert rep.val_nll < uniform - 10.0
    assert rep.val_median_kappa > 3 * D  # concentrated well beyond the initial κ = d
    # The report describes the returned weights: its NLLs recombine into the NLL of all rows.
    mu, kappa = field.predict(poses)
    all_nll = float(vmf.nll(torch.tensor(mu), torch.tensor(kappa), torch.tensor(z)).mean())
    recombined = (rep.n_train * rep.train_nll + rep.n_val * rep.val_nll) / N
    assert all_nll == pytest.approx(recombined, rel=1e-4, abs=1e-3)
    d = rep.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert set(d) >= {"epochs_run", "seconds", "n_train", "n_val", "train_nll", "val_nll", "val_mean_cos",
                      "val_median_kappa", "best_epoch", "stopped_early"}


def test_same_seed_same_result_other_seed_differs(data):
    poses, z = data[0][:600], data[1][:600]
    cfg = dataclasses.replace(BASE, epochs=4)
    field, rep = train_field(poses, z, field_preset("tiny", D), cfg)
    field2, rep2 = train_field(poses, z, field_preset("tiny", D), cfg)
    a, b = rep.to_dict(), rep2.to_dict()
    a.pop("seconds"), b.pop("seconds")
    assert a == b
    for (k, v), (k2, v2) in zip(field.state_dict().items(), field2.state_dict().items()):
        assert k == k2 and torch.equal(v, v2), k
    field3, rep3 = train_field(poses, z, field_preset("tiny", D), dataclasses.replace(cfg, seed=1))
    assert not torch.equal(field3.mu_head.weight, field.mu_head.weight)
    assert rep3.val_nll != rep.val_nll


def test_literal_prior_lowers_kappa(data, trained):
    poses, z = data
    _, rep_d = trained
    _, rep_lit = train_field(poses, z, field_preset("tiny", D), dataclasses.replace(BASE, prior_scaling="kappa"))
    _, rep_none = train_field(poses, z, field_preset("tiny", D),
                              dataclasses.replace(BASE, prior_scaling="none", epochs=5))
    # docs-vmf.md: the literal Gamma(2, rate 0.5) on κ subtracts β from the target mean cosine, so κ
    # collapses; on κ/d it hardly moves κ. Mean direction is learnt either way.
    assert rep_lit.val_median_kappa < 0.3 * rep_d.val_median_kappa, (rep_lit, rep_d)
    # Both sit near the stationary point A_d(κ) = c − β' + (α−1)/κ, with β' = β (literal) or β/d,
    # c the mean residual cosine.
    for rep, beta_eff in ((rep_lit, 0.5), (rep_d, 0.5 / D)):
        c = rep.val_mean_cos
        pred = brentq(lambda k: float(vmf.mean_cosine(torch.tensor(k, dtype=torch.float64), D))
                      - (c - beta_eff + 1.0 / k), 1e-2, 1e5)
        assert 0.7 < rep.val_median_kappa / pred < 1.4, (rep.prior_scaling, rep.val_median_kappa, pred)
    assert rep_lit.val_nll > rep_d.val_nll
    assert rep_lit.val_mean_cos > 0.8
    assert rep_none.prior_scaling == "none" and np.isfinite(rep_none.val_nll)


def test_time_cap_and_no_validation_split(data):
    poses, z = data
    cfg = dataclasses.replace(BASE, epochs=100000, max_seconds=0.5, patience=None)
    _, rep = train_field(poses[:500], z[:500], field_preset("tiny", D), cfg)
    assert rep.stop_reason == "max_seconds" and not rep.stopped_early
    assert rep.seconds < 5.0
    _, rep0 = train_field(poses[:300], z[:300], field_preset("tiny", D),
                          dataclasses.replace(BASE, val_fraction=0.0, epochs=2))
    assert rep0.n_val == 0 and rep0.n_train == 300 and rep0.val_nll is None and rep0.best_epoch == 2
    assert json.loads(json.dumps(rep0.to_dict()))["val_mean_cos"] is None


def test_given_normalisation_is_used(data):
    poses, z = data
    field, _ = train_field(poses[:100], z[:100], field_preset("tiny", D), dataclasses.replace(BASE, epochs=1),
                           pos_offset=np.array([5.0, 5.0, 1.0]), pos_scale=np.array([6.0, 6.0, 2.0]))
    assert field.describe()["pos_offset"] == [5.0, 5.0, 1.0]
    assert field.describe()["pos_scale"] == [6.0, 6.0, 2.0]


def test_bad_inputs_raise(data):
    poses, z = data
    poses, z = poses[:50], z[:50]
    cfg = field_preset("tiny", D)
    one = dataclasses.replace(BASE, epochs=1)
    with pytest.raises(CaptureError, match="mismatch: 50 poses but 49"):
        train_field(poses, z[:49], cfg, one)
    bad = poses.copy()
    bad[7, 2] = np.nan
    with pytest.raises(CaptureError, match="row 7"):
        train_field(bad, z, cfg, one)
    badz = z.copy()
    badz[3, 5] = np.inf
    with pytest.raises(CaptureError, match="row 3.*embeddings"):
        train_field(poses, badz, cfg, one)
    badq = poses.copy()
    badq[4, 3:] = 0
    with pytest.raises(CaptureError, match="zero quaternion"):
        train_field(badq, z, cfg, one)
    with pytest.raises(CaptureError, match="dimension 32 but field_cfg.dim = 64"):
        train_field(poses, z, field_preset("tiny", 64), one)
    with pytest.raises(CaptureError, match=r"\[N, 7\]"):
        train_field(poses[:, :6], z, cfg, one)
    with pytest.raises(CaptureError, match="zero embedding"):
        train_field(poses, np.zeros_like(z), cfg, one)
    with pytest.raises(ValueError):  # CaptureError is a ValueError
        train_field(poses[:0], z[:0], cfg, one)


@pytest.mark.parametrize("kwargs,field_name", [
    (dict(epochs=0), "epochs"),
    (dict(batch_size=0), "batch_size"),
    (dict(lr=-1.0), "lr"),
    (dict(val_fraction=1.0), "val_fraction"),
    (dict(patience=0), "patience"),
    (dict(grad_clip=0.0), "grad_clip"),
    (dict(prior_scaling="scale"), "prior_scaling"),
    (dict(prior_alpha=0.0), "prior_alpha"),
    (dict(schedule="step"), "schedule"),
    (dict(max_seconds=-1.0), "max_seconds"),
    (dict(seed=-1), "seed"),
])
def test_bad_train_config_rejected(kwargs, field_name):
    with pytest.raises(ConfigError, match=f"TrainConfig.{field_name} = "):
        TrainConfig(**kwargs)


def test_presets_valid():
    assert set(TRAIN_PRESETS) == {"tiny", "small", "default"}
    assert all(isinstance(c, TrainConfig) for c in TRAIN_PRESETS.values())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message for a missing CUDA device")
def test_unavailable_device_is_a_config_error(data):
    poses, z = data
    with pytest.raises(ConfigError, match="device='cpu'"):
        train_field(poses[:20], z[:20], field_preset("tiny", D), dataclasses.replace(BASE, device="cuda"))


def test_progress_bar_runs(data, capsys):
    poses, z = data
    _, rep = train_field(poses[:100], z[:100], field_preset("tiny", D),
                         dataclasses.replace(BASE, epochs=2, progress=True))
    assert rep.epochs_run == 2
    assert "train field" in capsys.readouterr().err


def test_rare_view_weights_favour_views_unlike_their_neighbours():
    from lamp_core.geometry import camera_quat_from_yaw
    from lamp_core.train import rare_view_weights

    rng = np.random.default_rng(0)
    n = 200
    pos = np.stack([np.linspace(0, 50, n), np.zeros(n), np.full(n, 1.2)], 1)
    poses = np.concatenate([pos, camera_quat_from_yaw(np.zeros(n))], 1)
    z = np.tile(rng.normal(size=32), (n, 1)) + 0.01 * rng.normal(size=(n, 32))
    z[100] = rng.normal(size=32)  # one view sees something its neighbours do not
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    w = rare_view_weights(poses, z, strength=2.0)
    assert w.shape == (n,) and w.dtype == np.float32
    assert w.mean() == pytest.approx(3.0, rel=1e-5) and (w >= 1.0).all()
    assert int(np.argmax(w)) == 100
    with pytest.raises(ConfigError, match="rare_view_weight"):
        TrainConfig(rare_view_weight=-1.0)


def test_hard_view_weights_mark_the_worst_share_at_mean_one():
    last = torch.tensor([0.0, 5.0, 1.0, 9.0, 2.0, 3.0, 4.0, 8.0, 6.0, 7.0])
    w = hard_view_weights(last, share=0.2, weight=3.0)
    assert w.mean().item() == pytest.approx(1.0, rel=1e-6)
    hard = set(torch.nonzero(w > w.min()).flatten().tolist())
    assert hard == {3, 7}  # the two highest objectives
    assert (w[3] / w[0]).item() == pytest.approx(4.0)
    assert torch.equal(hard_view_weights(last, share=0.01, weight=1.0) > 1, last == last.max())  # at least one
    for bad in (dict(hard_view_weight=-1.0), dict(hard_view_share=0.0), dict(hard_view_share=1.0)):
        with pytest.raises(ConfigError, match="hard_view"):
            TrainConfig(**bad)


def test_hard_view_mining_fits_a_rarely_seen_thing_better():
    # A thing B in 4% of the views (one corner), A everywhere else: mining the worst-fitted views each
    # epoch pulls the field towards B there, at the same epochs, seed and step count.
    rng = np.random.default_rng(0)
    n, d = 3000, 32
    xy = rng.uniform(0, 20, (n, 2))
    poses = np.concatenate([xy, np.full((n, 1), 1.2), camera_quat_from_yaw(rng.uniform(0, 2 * np.pi, n))], 1)
    a, b = (x / np.linalg.norm(x) for x in rng.standard_normal((2, d)))
    spot = (xy[:, 0] > 16) & (xy[:, 1] > 16) & (rng.random(n) < 0.6)
    z = np.where(spot[:, None], b, a) + 0.05 * rng.standard_normal((n, d))
    z = (z / np.linalg.norm(z, axis=1, keepdims=True)).astype(np.float32)
    cfg = dataclasses.replace(BASE, epochs=15, patience=None, val_fraction=0.1)
    plain, _ = train_field(poses, z, field_preset("tiny", d), cfg)
    mined, rep = train_field(poses, z, field_preset("tiny", d), dataclasses.replace(cfg, hard_view_weight=4.0,
                                                                                     hard_view_share=0.05))
    fit = {k: (f.predict(poses[spot])[0] * z[spot]).sum(1).mean() for k, f in (("plain", plain), ("mined", mined))}
    assert fit["mined"] > fit["plain"] + 0.02
    assert rep.epochs_run == 15
    # Off (the default): the same training step for step.
    again, _ = train_field(poses, z, field_preset("tiny", d), dataclasses.replace(cfg, hard_view_share=0.3))
    for p, q in zip(plain.parameters(), again.parameters()):
        assert torch.equal(p, q)
