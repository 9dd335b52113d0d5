"""benchmarks/field_mixture_pool.py: pooling per-seed mixture results, the paired differences, the goal check."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
_spec = importlib.util.spec_from_file_location("field_mixture_pool", ROOT / "benchmarks" / "field_mixture_pool.py")
pool_mod = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pool_mod)

DENSE = pool_mod.DENSE


def _doc(seed, rows, queries, capture="."):
    out = []
    for name, build, succ, nbytes in rows:
        s = np.asarray(succ, int)
        size = np.array([q["size_class"] for q in queries])
        out.append({"row": name, "build": build, "success": s.tolist(), "bytes_at_rest": nbytes,
                    "sr_easy": float(s[size == "large"].mean()), "sr_hard": float(s[size == "small"].mean()),
                    "sr_all": float(s.mean())})
    return {"seed": seed, "preset": "campus", "capture": capture, "commit": "abc", "builds": ["C=1", "C=2"],
            "present_queries": len(queries), "rows": out}


def _queries(n_obj=4, per=2):
    return [{"object": f"o{i}", "size_class": "large" if i % 2 == 0 else "small"} for i in range(n_obj)
            for _ in range(per)]


def test_pool_means_pairs_and_goal():
    q = _queries()  # o0 o0 o1 o1 o2 o2 o3 o3: large, small, large, small
    c1 = [1, 1, 0, 0, 1, 1, 0, 0]
    c2 = [1, 1, 1, 1, 1, 1, 0, 0]  # wins object o1 (small)
    dense = [1, 1, 1, 1, 1, 1, 1, 1]
    docs = [_doc(s, [(DENSE, None, dense, 100.0), ("field only", "C=1", c1, 5.0), ("field only", "C=2", c2, 6.0)],
                 q) for s in (1, 2)]
    out = pool_mod.pool(docs, [q, q], n=500)
    rows = {(r["row"], r["build"]): r for r in out["rows"]}
    assert rows["field only", "C=2"]["sr_hard"] == pytest.approx(0.5)
    assert rows["field only", "C=1"]["sr_hard"] == 0 and rows["field only", "C=1"]["sr_easy"] == 1
    assert rows["field only", "C=2"]["sr_hard_per_seed"] == {"1": 0.5, "2": 0.5}
    pd = {(p["build"], p["minus"]): p for p in out["paired"]}
    c2c1 = pd["C=2", "C=1"]
    assert c2c1["hard"]["diff"] == pytest.approx(0.5) and c2c1["easy"]["diff"] == 0 and c2c1["seeds"] == [1, 2]
    assert c2c1["easy"]["ci_objects"] == [0, 0]
    lo, hi = c2c1["hard"]["ci_objects"]
    assert 0 <= lo <= 0.5 <= hi <= 1
    assert pd["C=2", DENSE]["hard"]["diff"] == pytest.approx(-0.5)
    assert ("C=1", "C=1") not in pd
    goal = {g["build"]: g for g in out["field_only_goal"]}
    assert goal["C=2"]["bytes_ratio"] == pytest.approx(0.06) and goal["C=2"]["hard_minus_dense"] == pytest.approx(-0.5)
    assert not goal["C=2"]["met"]
    md = pool_mod.render(out, ["a.json", "b.json"])
    assert "pooled over seeds 1, 2" in md and "| C=2 | 0.060 | -0.500 | +0.000 | no |" in md


def test_goal_met_when_field_matches_dense_on_hard_and_is_close_on_easy():
    q = _queries(n_obj=100, per=1)
    size = np.array([x["size_class"] for x in q])
    dense = (np.arange(100) % 4 < 2).astype(int)
    field = dense.copy()
    field[np.flatnonzero((size == "large") & (dense == 1))[:1]] = 0  # one easy query of 50 lost: -0.02
    out = pool_mod.pool([_doc(1, [(DENSE, None, dense, 100.0), ("field only", "C=2", field, 9.0)], q)], [q], n=200)
    g = out["field_only_goal"][0]
    assert g["easy_minus_dense"] == pytest.approx(-0.02) and g["met"]
    out = pool_mod.pool([_doc(1, [(DENSE, None, dense, 100.0), ("field only", "C=2", field, 11.0)], q)], [q], n=200)
    assert not out["field_only_goal"][0]["met"]  # over 1/10 of the bytes


def test_queries_rebuilt_from_truth(tmp_path):
    truth = {"objects": [{"id": "a", "size_class": "large", "queries": ["x", "y", "z"]},
                         {"id": "b", "size_class": "small", "queries": ["u", "v"]}]}
    (tmp_path / "truth.json").write_text(json.dumps(truth))
    doc = {"seed": 0, "preset": "campus", "capture": str(tmp_path), "present_queries": 12}
    qs = pool_mod.queries_of(doc, queries_per_object=2, starts=3)
    assert [x["object"] for x in qs] == ["a"] * 6 + ["b"] * 6 and qs[-1]["size_class"] == "small"
    with pytest.raises(ValueError):
        pool_mod.queries_of({**doc, "present_queries": 10}, queries_per_object=2, starts=3)
    assert pool_mod.queries_of({**doc, "queries": [{"object": "q", "size_class": "large"}]}) == \
        [{"object": "q", "size_class": "large"}]
