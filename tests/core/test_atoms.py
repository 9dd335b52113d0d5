"""Site atoms (``lamp_core.atoms``): a sparse dictionary of the capture's embeddings that recovers
planted components, stored in fp16 in bundles of format /3, and the third feature of the planner's
"not on this map" confidence; /2 bundles (none) still load and use the two-feature calibration."""

import json

import numpy as np
import pytest

from lamp_core.atoms import ATOMS_FILE, atom_match, fit_atoms
from lamp_core.bundle import load_bundle, save_bundle
from lamp_core.errors import BundleError
from lamp_core.planner import FOUND_CALIBRATION, FOUND_CALIBRATION_ATOMS, Planner

META = {"site": "toy", "level": "L1", "elevation": 0.0, "encoder": "test:enc", "embedding_dim": 32}


def _unit(x):
    x = np.asarray(x, dtype=np.float32)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _mixtures(rng, n=1500, k=6, d=32):
    """Views that each mix a shared background with one or two of ``k`` planted components."""
    comps = _unit(rng.normal(size=(k, d)))
    bg = _unit(rng.normal(size=d))
    w = np.zeros((n, k), np.float32)
    for i in range(n):
        w[i, rng.choice(k, rng.integers(1, 3), replace=False)] = rng.uniform(0.5, 1.0)
    x = 1.5 * bg + w @ comps + 0.05 * rng.normal(size=(n, d))
    return _unit(x), comps


def test_atoms_recover_planted_components_and_are_deterministic():
    rng = np.random.default_rng(0)
    x, comps = _mixtures(rng, k=12)
    a = fit_atoms(x, 24, sample=1000, iterations=30)
    assert a.shape == (24, 32) and a.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    best = np.abs(comps @ a.T).max(1)  # each planted component's best atom
    chance = np.abs(comps @ _unit(rng.normal(size=(24, 32))).T).max(1)  # a random dictionary's
    assert best.min() > 0.85 and best.min() > chance.max() + 0.2, (best, chance)
    np.testing.assert_array_equal(a, fit_atoms(x, 24, sample=1000, iterations=30))
    # A goal along a planted component matches an atom far better than a random direction does.
    z_off = _unit(rng.normal(size=32))
    assert atom_match(a, comps[0]) > 0.8 > atom_match(a, z_off) + 0.2
    assert fit_atoms(x[:5], 128).shape == (5, 32)  # never more atoms than embeddings
    with pytest.raises(ValueError, match="embeddings"):
        fit_atoms(np.zeros((0, 32)))


def test_atoms_round_trip_in_fp16_and_bundles_without_them_load(tmp_path, toy_field, toy_graph):
    a = _unit(np.random.default_rng(1).normal(size=(5, 32)))
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph, atoms=a)
    meta = json.loads((out / "bundle.json").read_text())
    assert meta["format"] == "lamp-bundle/3" and meta["parts"][ATOMS_FILE]["role"] == "atoms"
    m = load_bundle(out)
    assert (m.atoms * a).sum(1).min() > 0.9999  # fp16 at rest, renormalised
    assert m.planner.found_calibration == FOUND_CALIBRATION_ATOMS
    # A /2 bundle (no atoms) loads; its confidence uses the two-feature calibration.
    plain = save_bundle(tmp_path / "p", meta=META, field=toy_field, graph=toy_graph)
    pm = json.loads((plain / "bundle.json").read_text())
    (plain / "bundle.json").write_text(json.dumps({**pm, "format": "lamp-bundle/2"}))
    old = load_bundle(plain, verify=False)
    assert old.atoms is None and old.planner.found_calibration == FOUND_CALIBRATION
    # A malformed atoms file is a bundle error, not a crash.
    from safetensors.numpy import save_file

    save_file({"atoms": np.zeros((3, 31), np.float16)}, str(out / ATOMS_FILE))
    with pytest.raises(BundleError, match="atoms"):
        load_bundle(out, verify=False)


def test_confidence_rises_with_the_atom_match(toy_field, toy_graph):
    """Same coarse scores, same goal: a site whose atoms hold the goal's direction is more confident
    than one whose atoms do not; a calibration that needs atoms falls back without them."""
    mu, kappa = toy_field.predict(toy_graph.poses)
    z = _unit(np.random.default_rng(2).normal(size=32))
    others = _unit(np.random.default_rng(3).normal(size=(4, 32)))
    others = _unit(others - (others @ z)[:, None] * z)  # orthogonal to the goal
    with_goal = Planner(toy_field, toy_graph, mu, kappa, atoms=np.concatenate([others, z[None]]))
    without = Planner(toy_field, toy_graph, mu, kappa, atoms=others)
    hs, ss = with_goal._coarse_scores(z)
    assert FOUND_CALIBRATION_ATOMS["w_atom"] > 0
    assert with_goal.confidence(hs, ss, z) > without.confidence(hs, ss, z)
    assert atom_match(with_goal.atoms, z) == pytest.approx(1.0, abs=1e-5)
    no_atoms = Planner(toy_field, toy_graph, mu, kappa, found_calibration=FOUND_CALIBRATION_ATOMS)
    assert no_atoms.found_calibration == FOUND_CALIBRATION
