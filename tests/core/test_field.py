"""LanguageField: sign invariance, shapes, bounds, normalisation, persistence, config checks."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import numpy as np
import pytest
import torch

from lamp_core.errors import BundleError, ConfigError, QueryError
from lamp_core.field import (FIELD_ARCH, FIELD_PRESETS, FieldConfig, LanguageField, bounds_normalisation,
                             field_preset, load_field, quat_to_matrix_entries, save_field)
from lamp_core.geometry import quat_to_matrix

D = 48


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.uniform(-5, 5, (n, 3)), q], axis=1)  # [n, 7]


@pytest.fixture(scope="module")
def field() -> LanguageField:
    torch.manual_seed(0)
    return LanguageField(field_preset("tiny", D), [0.0, 0.0, 0.0], [5.0, 5.0, 5.0]).eval()


def test_quat_and_minus_quat_give_bit_identical_outputs(field):
    p = random_poses(64)
    neg = p.copy()
    neg[:, 3:] *= -1
    with torch.no_grad():
        mu1, lk1 = field(torch.tensor(p, dtype=torch.float32))
        mu2, lk2 = field(torch.tensor(neg, dtype=torch.float32))
    assert torch.equal(mu1, mu2) and torch.equal(lk1, lk2)
    m1, k1 = field.predict(p)
    m2, k2 = field.predict(neg)
    assert np.array_equal(m1, m2) and np.array_equal(k1, k2)
    # Different rotations do give different outputs (the orientation is used at all).
    other = p.copy()
    other[:, 3:] = random_poses(64, seed=1)[:, 3:]
    assert not np.allclose(field.predict(other)[0], m1)


def test_rotation_entries_match_geometry():
    q = random_poses(20)[:, 3:]
    r = quat_to_matrix_entries(torch.tensor(3.0 * q)).numpy().reshape(-1, 3, 3)  # any norm
    assert np.allclose(r, quat_to_matrix(q), atol=1e-12)


def test_shapes_unit_mu_and_initial_kappa(field):
    mu, lk = field(torch.tensor(random_poses(10), dtype=torch.float64))  # float64 input accepted
    assert mu.shape == (10, D) and lk.shape == (10,) and mu.dtype == torch.float32
    assert torch.allclose(mu.norm(dim=-1), torch.ones(10), atol=1e-5)
    assert torch.allclose(torch.exp(lk), torch.full((10,), float(D)), rtol=1e-4)  # κ ≈ dim at init
    f2 = LanguageField(field_preset("tiny", D, init_kappa=300.0), [0, 0, 0], [1, 1, 1])
    assert np.allclose(f2.predict(random_poses(5))[1], 300.0, rtol=1e-4)
    m, k = field.predict(random_poses(0))
    assert m.shape == (0, D) and k.shape == (0,)


def test_kappa_stays_within_bounds_for_extreme_heads():
    cfg = field_preset("tiny", D)
    f = LanguageField(cfg, [0, 0, 0], [1, 1, 1])
    with torch.no_grad():
        f.kappa_head.weight.normal_(0.0, 100.0)
    _, k = f.predict(random_poses(500) * np.array([50, 50, 50, 1, 1, 1, 1]))
    lo, hi = math.exp(cfg.log_kappa_min), math.exp(cfg.log_kappa_max)
    assert np.isfinite(k).all()
    assert k.min() >= lo * (1 - 1e-5) and k.max() <= hi * (1 + 1e-5)
    assert k.min() < 1.0 and k.max() > 1e4  # both ends reachable


def test_gradient_reaches_pose_input(field):
    x = torch.tensor(random_poses(8), dtype=torch.float32, requires_grad=True)
    goal = torch.nn.functional.normalize(torch.randn(D), dim=0)
    mu, lk = field(x)
    ((mu @ goal).sum() + lk.sum()).backward()
    assert torch.isfinite(x.grad).all()
    assert float(x.grad[:, :3].abs().sum()) > 0 and float(x.grad[:, 3:].abs().sum()) > 0


def test_predict_matches_forward_and_is_batched(field):
    p = random_poses(100)
    with torch.no_grad():
        mu, lk = field(torch.tensor(p, dtype=torch.float32))
    m_big, k_big = field.predict(p)
    m_small, k_small = field.predict(p, batch_size=7)
    assert m_big.dtype == np.float32 and k_big.dtype == np.float32
    assert np.allclose(m_big, mu.numpy(), atol=1e-6) and np.allclose(k_big, torch.exp(lk).numpy(), rtol=1e-5)
    assert np.allclose(m_small, m_big, atol=1e-6) and np.allclose(k_small, k_big, rtol=1e-5)
    with pytest.raises(QueryError, match=r"\[N, 7\]"):
        field.predict(np.zeros((3, 6)))
    bad = p[:3].copy()
    bad[1, 0] = np.nan
    with pytest.raises(QueryError, match="row 1"):
        field.predict(bad)
    bad = p[:3].copy()
    bad[2, 3:] = 0
    with pytest.raises(QueryError, match="row 2"):
        field.predict(bad)
    with pytest.raises(QueryError):
        field(torch.zeros(4, 3))


def test_bounds_normalisation():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-30, 70, (200, 1)), rng.uniform(5, 6, (200, 1)),
                          np.full((200, 1), 1.5)], axis=1)  # flat: all at z = 1.5
    off, sc = bounds_normalisation(pts, margin=0.1)
    assert off.shape == (3,) and sc.shape == (3,)
    n = (pts - off) / sc
    assert np.abs(n).max() <= 1.0 / 1.1 + 1e-9
    assert np.abs(n[:, 0]).max() == pytest.approx(1 / 1.1)
    assert sc[2] == 1.0 and off[2] == pytest.approx(1.5)  # flat axis: min_scale, not 0
    assert sc[1] == 1.0  # half-extent 0.55 < min_scale
    with pytest.raises(ConfigError):
        bounds_normalisation(np.zeros((0, 3)))
    with pytest.raises(ConfigError, match="row 1"):
        bounds_normalisation(np.array([[0, 0, 0], [np.inf, 0, 0]]))
    with pytest.raises(ConfigError, match="margin"):
        bounds_normalisation(pts, margin=-1)


def test_describe_round_trip_is_json(field):
    desc = field.describe()
    assert desc["arch"] == FIELD_ARCH and desc["dim"] == D
    assert desc["pos_scale"] == [5.0, 5.0, 5.0]
    again = LanguageField.from_description(json.loads(json.dumps(desc)))
    assert again.describe() == desc and again.cfg == field.cfg
    with pytest.raises(BundleError, match="arch"):
        LanguageField.from_description({**desc, "arch": "lamp-field/0"})
    with pytest.raises(BundleError, match="unknown"):
        LanguageField.from_description({**desc, "colour": 3})
    with pytest.raises(BundleError, match="pos_scale"):
        LanguageField.from_description({k: v for k, v in desc.items() if k != "pos_scale"})


def test_save_load_round_trip(tmp_path):
    path = tmp_path / "field.safetensors"
    field = LanguageField(field_preset("tiny", D), [1.0, -2.0, 0.5], [4.0, 3.0, 1.0]).eval()
    with torch.no_grad():  # make κ vary with the pose, so the head's weights are checked too
        field.kappa_head.weight.normal_(0.0, 0.1)
    save_field(field, path, weights_dtype="float32")
    raw = path.read_bytes()
    header_len = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + header_len])  # a safetensors header, not a pickle
    assert header["__metadata__"]["arch"] == FIELD_ARCH
    p = random_poses(50)
    ref = field.predict(p)
    for desc in (field.describe(), None):
        loaded = load_field(path, desc)
        assert not loaded.training
        out = loaded.predict(p)
        assert np.array_equal(out[0], ref[0]) and np.array_equal(out[1], ref[1])
    wrong = {**field.describe(), "hidden": 64}
    with pytest.raises(BundleError, match="do not match"):
        load_field(path, wrong)
    moved = {**field.describe(), "pos_offset": [0.0, 0.0, 0.0]}
    with pytest.raises(BundleError, match="pos_offset"):
        load_field(path, moved)
    with pytest.raises(BundleError, match="not found"):
        load_field(tmp_path / "missing.safetensors", field.describe())
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(BundleError, match="cannot read"):
        load_field(tmp_path / "junk.safetensors", field.describe())


def test_presets_build_and_unknown_preset():
    assert set(FIELD_PRESETS) == {"tiny", "small", "default", "grid"}
    assert field_preset("default", 512) == FieldConfig(dim=512)
    for name in FIELD_PRESETS:
        f = LanguageField(field_preset(name, 384), [0, 0, 0], [1, 1, 1])
        assert f.predict(random_poses(3))[0].shape == (3, 384)
    assert FieldConfig(dim=64).encoding_dim == 3 * 21 + 9 * 9
    with pytest.raises(ConfigError, match="preset"):
        field_preset("huge", 384)


@pytest.mark.parametrize("kwargs,field_name", [
    (dict(dim=16), "dim"),
    (dict(dim=True), "dim"),
    (dict(dim=64, hidden=0), "hidden"),
    (dict(dim=64, depth=0), "depth"),
    (dict(dim=64, depth=4, skip_at=4), "skip_at"),
    (dict(dim=64, skip_at=0), "skip_at"),
    (dict(dim=64, pos_freqs=-1), "pos_freqs"),
    (dict(dim=64, rot_freqs=2.5), "rot_freqs"),
    (dict(dim=64, log_kappa_min=3.0, log_kappa_max=2.0), "log_kappa_max"),
    (dict(dim=64, log_kappa_min=float("nan")), "log_kappa_min"),
    (dict(dim=64, init_kappa=1e6), "init_kappa"),
    (dict(dim=64, init_kappa=0.0), "init_kappa"),
    (dict(dim=64, log_kappa_max=math.log(50.0)), "init_kappa"),  # κ = dim above the bound
])
def test_bad_config_rejected_with_field_and_value(kwargs, field_name):
    with pytest.raises(ConfigError, match=f"FieldConfig.{field_name} = "):
        FieldConfig(**kwargs)


def test_config_is_frozen_and_bad_normalisation_rejected():
    cfg = FieldConfig(dim=64, skip_at=None)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dim = 32  # type: ignore[misc]
    assert LanguageField(cfg, [0, 0, 0], [1, 1, 1]).predict(random_poses(2))[0].shape == (2, 64)
    with pytest.raises(ConfigError, match="pos_scale"):
        LanguageField(cfg, [0, 0, 0], [1, 0, 1])
    with pytest.raises(ConfigError, match="pos_offset"):
        LanguageField(cfg, [0, 0], [1, 1, 1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.gpu
def test_cuda_matches_cpu(field):
    p = random_poses(256)
    ref = field.predict(p)
    gpu = LanguageField.from_description(field.describe())
    gpu.load_state_dict(field.state_dict())
    out = gpu.to("cuda").eval().predict(p)
    assert np.allclose(out[0], ref[0], atol=1e-4) and np.allclose(out[1], ref[1], rtol=1e-3)


def test_float16_at_rest_round_trips_within_tolerance(tmp_path):
    """Default save: weights as float16 (half the bytes), buffers float32; loaded back as float32.
    Stated tolerance: every μ within cosine 0.999 of the original, κ within 2 %."""
    field = LanguageField(field_preset("tiny", D), [120.0, -80.0, 1.2], [170.0, 170.0, 1.0]).eval()
    with torch.no_grad():
        field.kappa_head.weight.normal_(0.0, 0.1)
    save_field(field, tmp_path / "f16.safetensors")
    save_field(field, tmp_path / "f32.safetensors", weights_dtype="float32")
    assert (tmp_path / "f16.safetensors").stat().st_size < 0.55 * (tmp_path / "f32.safetensors").stat().st_size
    loaded = load_field(tmp_path / "f16.safetensors")
    assert all(v.dtype == torch.float32 for v in loaded.state_dict().values())
    assert torch.equal(loaded.pos_offset, field.pos_offset)  # normalisation kept exactly
    p = random_poses(200)
    p[:, :3] = p[:, :3] * 100 + np.array([120.0, -80.0, 1.2])
    (mu0, k0), (mu1, k1) = field.predict(p), loaded.predict(p)
    assert (mu0 * mu1).sum(1).min() > 0.999
    assert np.abs(k1 / k0 - 1).max() < 0.02
    with pytest.raises(ConfigError, match="weights_dtype"):
        save_field(field, tmp_path / "x.safetensors", weights_dtype="int4")


def test_floor_grid_shapes_gradients_and_locality():
    """The grid preset: encoding width includes L·F grid features; gradients reach the table and
    the pose; a table entry changes the field only near its cell (locality)."""
    cfg = field_preset("grid", D, grid_levels=3, grid_features=2, grid_coarsest_m=8.0, grid_finest_m=2.0,
                       grid_log2_size=8)
    field = LanguageField(cfg, [0.0, 0.0, 0.0], [20.0, 20.0, 1.0])
    assert cfg.encoding_dim == 3 * (1 + 2 * cfg.pos_freqs) + 9 * (1 + 2 * cfg.rot_freqs) + 6
    g = field.grid
    assert g.res[:, 0].tolist() == [5.0, 10.0, 20.0]  # 40 m extent / 8, 4, 2 m cells
    assert g.hashed.tolist() == [False, False, True]  # 21 x 21 corners > 2^8 entries: hashed
    poses = torch.as_tensor(random_poses(16), dtype=torch.float32).requires_grad_(True)
    mu, lk = field(poses)
    assert mu.shape == (16, D) and lk.shape == (16,)
    (mu.sum() + lk.sum()).backward()
    assert poses.grad is not None and torch.isfinite(poses.grad).all() and poses.grad[:, :2].abs().sum() > 0
    assert g.table.grad is not None and g.table.grad.abs().sum() > 0
    # locality: change the coarsest level's entry at corner (0, 0) (world (-20, -20)); a pose far
    # away (beyond one coarse cell) sees exactly the same features.
    near = torch.tensor([[-19.0, -19.0, 0.0]]) / field.pos_scale
    far = torch.tensor([[15.0, 15.0, 0.0]]) / field.pos_scale
    before_near, before_far = g(near).detach().clone(), g(far).detach().clone()
    with torch.no_grad():
        g.table[0] += 1.0
    assert not torch.equal(g(near), before_near)
    assert torch.equal(g(far), before_far)


def test_fields_written_before_the_grid_still_load():
    """A ``lamp-field/1`` description (no grid keys) still loads; an unknown arch names the fix."""
    field = LanguageField(field_preset("tiny", D), [0.0, 0.0, 0.0], [5.0, 5.0, 1.0])
    old = {k: v for k, v in field.describe().items() if not k.startswith("grid_")}
    old["arch"] = "lamp-field/1"
    loaded = LanguageField.from_description(old)
    assert loaded.grid is None and loaded.cfg.encoding_dim == field.cfg.encoding_dim
    with pytest.raises(BundleError, match="rebuild the map"):
        LanguageField.from_description({**old, "arch": "lamp-field/9"})
