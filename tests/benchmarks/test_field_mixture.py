"""benchmarks/field_mixture.py: its build specs, the paired differences and the report."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("field_mixture_script", ROOT / "benchmarks" / "field_mixture.py")
fm = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fm)


def test_build_specs():
    assert fm.parse_build("1") == (1, True) and fm.parse_build(" 2:nostop") == (2, False)
    for bad in ("0", "x", "2:stop", "-1", ""):
        with pytest.raises(ValueError):
            fm.parse_build(bad)
    assert fm.build_overrides(1, True, {}) == {}
    assert fm.build_overrides(1, False, {"lr": 1e-3}) == {"lr": 1e-3, "patience": None}
    assert fm.build_overrides(2, True, {"field_overrides": {"hidden": 64}}) == \
        {"field_overrides": {"hidden": 64, "components": 2}}
    assert fm.build_label(2, False) == "C=2 no early stop" and fm.build_label(1, True) == "C=1"


def _rows(success, objects, size):
    return [{"success": bool(s), "object": o, "size_class": size} for s, o in zip(success, objects)]


def test_paired_difference_and_its_intervals():
    rng = np.random.default_rng(1)
    objects = np.repeat(np.arange(20), 6)  # 20 objects x 6 queries, as a campus size class
    per_object = rng.random(20) < 0.5  # whole objects succeed or fail together under b...
    b = per_object[objects]
    a = b.copy()
    a[objects < 4] = True  # ...and a wins 4 more objects outright
    gain = float(np.mean(a) - np.mean(b))
    p = fm.paired(_rows(a, objects, "small"), _rows(b, objects, "small"), "small", n=4000)
    assert p["diff"] == pytest.approx(gain) and p["n"] == 120 and p["objects"] == 20
    lo_q, hi_q = p["ci_queries"]
    lo_o, hi_o = p["ci_objects"]
    assert lo_q <= gain <= hi_q and lo_o <= gain <= hi_o
    # queries of one object move together: resampling queries understates the spread
    assert hi_o - lo_o > 1.5 * (hi_q - lo_q)
    # the same queries against themselves: zero with a zero-width interval
    same = fm.paired(_rows(a, objects, "small"), _rows(a, objects, "small"), None)
    assert same["diff"] == 0 and same["ci_objects"] == [0, 0]
    # rows that do not align (other objects, other counts) give no difference
    assert fm.paired(_rows(a, objects, "small"), _rows(b, objects[::-1], "small"), None) is None
    assert fm.paired(_rows(a, objects, "small"), _rows(b[:10], objects[:10], "small"), None) is None
    assert fm.paired(_rows(a, objects, "small"), _rows(b, objects, "small"), "large") is None


def test_report_names_builds_pairs_and_memory():
    row = {"row": "field only", "build": "C=2", "components": 2, "min_weight": 1.0, "epochs_run": 70,
           "best_epoch": 67, "bytes_at_rest": 2.4e6, "coarse_cache_bytes": 37e6, "val_nll": -1201.3,
           "sr_easy": 0.775, "sr_hard": 0.475, "auc_score": 0.66, "found_present": 0.6, "rejected_absent": 0.75}
    pd = {"diff": 0.1, "ci_objects": [-0.05, 0.2], "ci_queries": [0.0, 0.15], "n": 120, "objects": 20}
    doc = {"preset": "campus", "seed": 4, "present_queries": 240, "absent_queries": 40, "success_radius_m": 8.0,
           "command": "python benchmarks/field_mixture.py --seed 4", "build_extra": {}, "commit": "abc1234",
           "load_avg": [2.5, 2.0, 1.0], "seconds": 100.0, "rows": [row],
           "paired": [{"row": "field only", "build": "C=2", "minus": "C=1", "easy": pd, "hard": pd, "all": None}],
           "memory": [{"build": "C=2", "served_bytes": 4.05e6, "resident_over_served": 1.9,
                       "resident": {"total": 7.7e6, "planner": 7.6e6, "coarse_index": 1.3e6}}]}
    md = fm.render(doc)
    assert "seed 4 (tuning seed)" in md and "Commit abc1234" in md and "load average at the end 2.5" in md
    assert "| field only | C=2 | 1 | 70 (67) | 2.40 MB |" in md and "77.5% | 47.5%" in md
    assert "| field only | C=2 | C=1 | +0.100 [-0.050, +0.200] | +0.100 [-0.050, +0.200] | — |" in md
    assert "| C=2 | 4.05 MB | 7.70 MB | 7.60 MB | 1.30 MB | 1.90x |" in md
    assert "(held-out seed)" in fm.render({**doc, "seed": 2})
