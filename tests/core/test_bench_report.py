"""The paper benchmark's verdicts and 'not found' accounting (lamp_core.bench.report, .found): fixtures
whose answers are known."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lamp_core.bench.cli import merge_results
from lamp_core.bench.config import HEADLINE, PAPER_LAMP
from lamp_core.bench.found import balanced_threshold, calibrate, load_thresholds, write_thresholds
from lamp_core.bench.report import (_absent_stats, aggregate, best_equal_memory, claims_table, fine_moves,
                                    is_memory_matched, paired_difference, render_markdown, source_sentence,
                                    verdict)

from test_bench import _fixture_doc

N = 40  # present rows per seed in the fixtures below


def _rows(success, *, score=0.5, found=None, seed=0):
    """``N`` present rows (alternately large and small objects) with the given successes."""
    out = []
    for j in range(N):
        s = success(j) if callable(success) else success
        out.append({"object": f"o{j}", "size_class": "large" if j % 2 else "small", "start": 0, "query": j,
                    "success": bool(s), "spl": float(bool(s)), "dist": 1.0 if s else 20.0, "length": 10.0,
                    "score": score(j) if callable(score) else score, "found": found(j) if callable(found) else found,
                    "confidence": None, "ms": 1.0})
    return out


def _set(doc, name, success, **kw):
    """Give every seed of row ``name`` the rows of ``success``."""
    key = next(v["key"] for v in doc["variants"] if v["name"] == name)
    for s, p in doc["results"][key]["per_seed"].items():
        p["rows"] = _rows(success, seed=int(s), **kw)
    return key


def _matched(doc) -> list[str]:
    """The main table's memory-matched baseline rows."""
    return [v["name"] for v in doc["variants"] if v["group"] == "main" and is_memory_matched(v)]


def _verdicts(doc) -> dict[str, tuple[str, str]]:
    """claim text -> (verdict, agrees)."""
    out = {}
    for ln in claims_table(doc)[2:]:
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        out[cells[0]] = (cells[-2], cells[-1])
    return out


def test_verdict_reads_the_interval_against_zero():
    assert verdict([0.01, 0.2]) == "yes" and verdict([-0.3, -0.02]) == "no"
    assert verdict([-0.01, 0.2]) == "tie" and verdict([0.0, 0.0]) == "tie" and verdict(None) == "tie"


def test_claims_have_known_verdicts():
    doc = _fixture_doc()
    _set(doc, HEADLINE, True)
    for name in _matched(doc):
        _set(doc, name, False)
    _set(doc, "Grid dense (0.5 m)", False)  # "the dense grid beats implicit": it loses every query
    _set(doc, "Node dense (every capture pose)", True)  # equal on every query: a tie
    _set(doc, "all three", lambda j: j % 2)
    _set(doc, "RN", lambda j: j % 2)
    got = _verdicts(doc)
    by = {k.split(" (")[0]: v for k, v in got.items()}
    assert by["implicit beats the best memory-matched baseline"] == ("yes", "yes")
    assert by["implicit beats the memory-matched sparse grid"] == ("yes", "yes")
    assert by["the dense grid beats implicit"] == ("no", "no")  # the paper says yes: disagrees
    assert by["implicit beats the dense node map"] == ("tie", "yes")  # the paper: on a par
    assert by["LAMP's score"] == ("tie", "no")  # the paper: +0.03
    # A measured difference the old rule scored by the paper's side: -0.02 easy is never "yes".
    _set(doc, "all three", lambda j: j % 2 and j not in (1,))
    assert _verdicts(doc)[next(k for k in got if k.startswith("LAMP's"))][0] in ("tie", "no")


def test_claim_one_uses_the_best_memory_matched_baseline():
    doc = _fixture_doc()
    _set(doc, HEADLINE, lambda j: j % 4 != 1)  # easy (odd j): 1 - 1/2 succeed
    for name in _matched(doc):
        _set(doc, name, False)
    _set(doc, "Grid sparse (memory-matched)", lambda j: j % 8 == 1)
    _set(doc, "Node sparse (memory-matched, random nodes)", lambda j: j % 2)  # every easy object: the best
    agg = aggregate(doc)
    assert best_equal_memory(doc, agg)["name"] == "Node sparse (memory-matched, random nodes)"
    (claim, (v, _)), = [(k, x) for k, x in _verdicts(doc).items() if k.startswith("implicit beats the best")]
    assert "(Node sparse (memory-matched, random nodes))" in claim and v == "no"  # 0.5 vs 1.0 on easy
    key_a = next(x["key"] for x in doc["variants"] if x["name"] == HEADLINE)
    key_b = next(x["key"] for x in doc["variants"] if x["name"] == "Node sparse (memory-matched, random nodes)")
    d = paired_difference(doc, key_a, key_b, "easy")
    assert d["diff"] == pytest.approx(-0.5) and d["ci"][1] < 0


def test_not_found_counts_as_failure_for_every_method():
    rows = _rows(True, found=lambda j: j < 30)  # 40 successes, 10 of them "not on this map"
    ab = _absent_stats(rows, [{"score": 0.1, "found": False}] * 4)
    assert ab["sr_found"] == pytest.approx(30 / 40) and ab["found_present"] == pytest.approx(0.75)
    assert ab["rejected_absent"] == 1.0
    # A baseline (no detector of its own): found is its best score against the calibrated threshold.
    rows = _rows(lambda j: j % 2, score=lambda j: 0.3 + 0.01 * j)  # scores 0.30 .. 0.69
    absent = [{"score": s, "found": None} for s in (0.2, 0.5, 0.6)]
    ab = _absent_stats(rows, absent, threshold=0.5)
    keep = [(j % 2) and 0.3 + 0.01 * j >= 0.5 for j in range(N)]
    assert ab["sr_found"] == pytest.approx(np.mean(keep)) and ab["rejected_absent"] == pytest.approx(1 / 3)
    assert ab["sr_found_easy"] == pytest.approx(np.mean([k for j, k in enumerate(keep) if j % 2]))
    assert _absent_stats(rows, absent)["sr_found"] is None  # no threshold: nothing claimed


def test_baseline_thresholds_reach_the_report():
    doc = _fixture_doc()
    name = "Node dense (every capture pose)"
    key = _set(doc, name, True, score=lambda j: 0.01 * j)
    doc["found_thresholds"] = {"preset": "tiny", "seeds": [0, 4], "source": "t.json",
                               "rows": {name: {"threshold": 0.2}}}
    a = aggregate(doc)[key]
    assert a["absent"]["sr_found"]["mean"] == pytest.approx(20 / 40) and a["found_by"].startswith("best score >=")
    assert a["sr_found_ci"][0] <= 0.5 <= a["sr_found_ci"][1]
    md = render_markdown(doc, aggregate(doc), [])
    assert "calibrated per row on the tuning seeds (t.json: preset tiny, seeds 0, 4" in md
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {name} |") and "nodes" in ln)
    assert line.split("|")[-2].strip().startswith("0.50 ± 0.00 [")  # SR, not found = failure


def test_detector_calibration_on_a_fixture(tmp_path):
    rng = np.random.default_rng(0)
    present, absent = rng.normal(0.6, 0.05, 900), rng.normal(0.4, 0.05, 100)  # 9:1, class-balanced anyway
    assert balanced_threshold(present, absent) == pytest.approx(0.5, abs=0.01)
    doc = _fixture_doc()
    name = "Grid sparse (memory-matched)"
    key = next(v["key"] for v in doc["variants"] if v["name"] == name)
    for s, p in doc["results"][key]["per_seed"].items():
        p["rows"] = _rows(True, score=lambda j: 0.55 + 0.001 * j)
        p["absent"] = [{"score": 0.35 + 0.001 * j, "found": None} for j in range(20)]
    entry = calibrate(doc, commit="abc")
    t = entry["rows"][name]
    assert 0.37 < t["threshold"] < 0.55 and t["accept_present"] == 1.0 and t["reject_absent"] == 1.0
    assert t["n_present"] == 2 * N and t["n_absent"] == 40 and entry["seeds"] == [1, 2]
    assert HEADLINE not in entry["rows"] and PAPER_LAMP not in entry["rows"]  # implicit rows have their own
    path = write_thresholds(entry, tmp_path / "th.json")
    back = load_thresholds("tiny", path)
    assert back["rows"][name]["threshold"] == t["threshold"] and back["commit"] == "abc"
    assert load_thresholds("campus", path) is None and json.loads(path.read_text())["format"]


def test_ablation_rows_are_shown_on_the_same_seeds():
    doc = _fixture_doc()
    key = next(v["key"] for v in doc["variants"] if v["name"] == "no prior")
    del doc["results"][key]["per_seed"]["2"]  # a retrained row on the first seed only
    base = next(v["key"] for v in doc["variants"] if v["name"] == "prior on κ/d (default)")
    for r in doc["results"][base]["per_seed"]["2"]["rows"]:
        r["success"] = False  # the default row's second seed differs from its first
    agg = aggregate(doc)
    md = render_markdown(doc, agg, [])
    block = md.split("## Ablation: prior on the concentration")[1].split("\n## ")[0]
    assert "All rows on seed 1." in block
    one = aggregate(doc, ["1"], keys=[base])[base]["all"]["success_rate"]["mean"]
    assert agg[base]["all"]["success_rate"]["mean"] != pytest.approx(one)  # the fixture's seeds differ
    line = next(ln for ln in block.splitlines() if ln.startswith("| prior on κ/d (default)"))
    assert f"| {one:.2f} [" in line
    # The coarse table's rows all ran on both seeds.
    assert "All rows on seeds 1, 2." in md.split("## Ablation: coarse stage")[1].split("\n## ")[0]


def test_fine_moves_share_closer():
    rows = [{"size_class": "large", "coarse_dist": 5.0, "dist": 3.0, "fine_travel_m": 2.0},
            {"size_class": "large", "coarse_dist": 5.0, "dist": 5.0, "fine_travel_m": 0.0},
            {"size_class": "small", "coarse_dist": 5.0, "dist": 6.0, "fine_travel_m": 1.0},
            {"size_class": "small", "coarse_dist": 5.0, "dist": 4.0, "fine_travel_m": 1.0}]
    fm = fine_moves(rows)
    assert fm["easy"]["closer"] == 0.5 and fm["easy"]["unmoved"] == 0.5 and fm["easy"]["closer_of_moved"] == 1.0
    assert fm["hard"]["closer"] == 0.5 and fm["hard"]["farther"] == 0.5 and fm["all"]["max_travel_m"] == 2.0


def test_memory_section_sets_rest_beside_ram():
    doc = _fixture_doc()
    md = render_markdown(doc, aggregate(doc), [])
    block = md.split("## Memory at rest and in RAM")[1].split("\n## ")[0]
    head = next(ln for ln in block.splitlines() if ln.startswith(f"| {HEADLINE} |"))
    assert head.endswith("| 3 | 1 | 1 |")  # fixture: RAM = 3 x at rest; the headline against itself
    first = next(ln for ln in block.splitlines() if ln.startswith("| Grid sparse (memory-matched) |"))
    cells = [c.strip() for c in first.strip("|").split("|")]
    assert cells[1:3] == ["1", "3"] and cells[4] == "3"  # 1 MB at rest, 3 MB in RAM


def test_results_of_seeds_run_apart_merge(tmp_path):
    from lamp_core.errors import ConfigError

    doc = _fixture_doc()
    a, b = json.loads(json.dumps(doc)), json.loads(json.dumps(doc))
    for d, keep in ((a, "1"), (b, "2")):
        d["seeds"] = [int(keep)]
        d["seed_info"] = {keep: d["seed_info"][keep]}
        for r in d["results"].values():
            r["per_seed"] = {keep: r["per_seed"][keep]}
    m = merge_results([a, b])
    assert m["seeds"] == [1, 2] and len(m["variants"]) == len(doc["variants"])
    k = doc["variants"][0]["key"]
    assert aggregate(m)[k]["all"]["success_rate"] == aggregate(doc)[k]["all"]["success_rate"]
    with pytest.raises(ConfigError, match="two results documents"):
        merge_results([a, a])


def test_a_merged_report_names_each_runs_commit():

    doc = _fixture_doc()
    a, b = json.loads(json.dumps(doc)), json.loads(json.dumps(doc))
    for d, keep, commit in ((a, "1", "a" * 40), (b, "2", "b" * 40)):
        d["seeds"] = [int(keep)]
        d["seed_info"] = {keep: d["seed_info"][keep]}
        d["source"] = {"commit": commit, "dirty": keep == "2"}
        for r in d["results"].values():
            r["per_seed"] = {keep: r["per_seed"][keep]}
    text = source_sentence(merge_results([a, b]))
    assert "seed(s) 1 (" in text and "at aaaaaaaaaa" in text
    assert "seed(s) 2 (" in text and "at bbbbbbbbbb with uncommitted changes" in text
    assert source_sentence(a) == "Commit aaaaaaaaaa."
