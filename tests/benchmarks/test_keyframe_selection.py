"""benchmarks/keyframe_selection.py: choice parsing and labels, fp16 rows; the pool's extra references."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ks = _load("keyframe_selection")
pool_mod = _load("field_mixture_pool")


def test_choices_parse_and_label():
    assert ks.parse_choice("dominant") == ("dominant", False)
    assert ks.parse_choice(" best+spread ") == ("best", True)
    for bad in ("worst", "best+more", "+spread", ""):
        with pytest.raises(ValueError, match="choice"):
            ks.parse_choice(bad)
    assert ks.choice_label("C=2", "dominant", False) == "C=2"  # today's choice pairs with the plain build
    assert ks.choice_label("C=2", "best", True) == "C=2, keyframes best+spread"
    assert ks.choice_label("C=1", "dominant", True) == "C=1, keyframes dominant+spread"
    assert ks.margin_label("C=2", 0.0) == "C=2" and ks.margin_label("C=2, keyframes best", 0.02) == \
        "C=2, keyframes best, margin 0.02"


def test_fp16_rows_are_unit_and_what_the_bundle_stores():
    rng = np.random.default_rng(0)
    e = rng.normal(size=(5, 64)).astype(np.float32) * 3
    r = ks.fp16_rows(e)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-6)
    unit = e / np.linalg.norm(e, axis=1, keepdims=True)
    assert np.abs(r - unit).max() < 2e-3 and not np.array_equal(r, unit)  # fp16 rounding, not a no-op
    np.testing.assert_array_equal(ks.fp16_rows(r), r)  # stable: stored once, the same after a reload


def test_pool_pairs_with_an_extra_reference():
    q = [{"object": f"o{i}", "size_class": "small"} for i in range(4)] + [{"object": "o4", "size_class": "large"}]
    rows = [("default map (field + keyframes)", b, s) for b, s in
            (("C=1", [0, 0, 1, 1, 1]), ("C=2", [1, 0, 0, 1, 1]), ("C=2, keyframes best", [1, 1, 0, 1, 0]))]
    doc = {"seed": 0, "preset": "campus", "capture": ".", "commit": "abc", "present_queries": 5,
           "builds": ["C=1", "C=2", "C=2, keyframes best"],
           "rows": [{"row": n, "build": b, "success": s, "bytes_at_rest": 1.0, "sr_easy": float(s[4]),
                     "sr_hard": float(np.mean(s[:4])), "sr_all": float(np.mean(s))} for n, b, s in rows]}
    out = pool_mod.pool([doc], [q], n=200, also=("C=2",))
    pd = {(p["build"], p["minus"]): p["hard"]["diff"] for p in out["paired"]}
    assert pd["C=2, keyframes best", "C=1"] == pytest.approx(0.25)
    assert pd["C=2, keyframes best", "C=2"] == pytest.approx(0.25)
    assert pd["C=2", "C=1"] == pytest.approx(0.0) and ("C=2", "C=2") not in pd
    easy = {(p["build"], p["minus"]): p["easy"]["diff"] for p in out["paired"]}
    assert easy["C=2, keyframes best", "C=2"] == pytest.approx(-1.0)
    assert ("C=1", "C=2") in pd  # the reference is paired with the extra one too
    assert len(pool_mod.pool([doc], [q], n=200)["paired"]) == 2  # without it: the first build only


def test_stored_rows_find_the_capture_rows_of_float32_keyframes():
    rng = np.random.default_rng(1)
    poses = np.concatenate([rng.uniform(0, 300, (50, 3)), rng.normal(size=(50, 4))], 1)
    rows = ks.stored_rows(poses, poses[[40, 3, 17]].astype(np.float32))
    assert rows.tolist() == [3, 17, 40]
    with pytest.raises(SystemExit, match="another capture"):
        ks.stored_rows(poses, poses[[3]] + 0.5)


def test_pool_takes_one_seed_from_two_results_once():
    q = [{"object": f"o{i}", "size_class": "small" if i % 2 else "large"} for i in range(4)]

    def doc(builds, rows):
        return {"seed": 0, "preset": "campus", "capture": ".", "commit": "abc", "present_queries": 4,
                "builds": builds, "rows": [{"row": "field only", "build": b, "success": s, "bytes_at_rest": 1.0,
                                            "sr_easy": 0.0, "sr_hard": 0.0, "sr_all": 0.0} for b, s in rows]}

    plain = doc(["C=2"], [("C=2", [1, 0, 1, 0])])
    mined = doc(["C=2, mined"], [("C=2, mined", [1, 1, 1, 0])])
    out = pool_mod.pool([plain, mined], [q, q], n=100)
    assert out["seeds"] == [0]
    p = next(p for p in out["paired"] if p["build"] == "C=2, mined")
    assert p["minus"] == "C=2" and p["all"]["diff"] == pytest.approx(0.25) and p["all"]["n"] == 4
    with pytest.raises(ValueError, match="different queries"):
        pool_mod.pool([plain, mined], [q, q[::-1]], n=100)
