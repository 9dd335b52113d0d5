"""benchmarks/bench_update.py: the repeated-updates scenario (five updates in a row) and the union."""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from lamp_core.bundle import bundle_digest, read_meta
from lamp_core.capture import read_capture
from lamp_core.errors import LampError
from lamp_core.sim.scenario import ScenarioConfig, write_fresh, write_repeated, write_scenario

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("bench_update_script", ROOT / "benchmarks" / "bench_update.py")
bu = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bu)

TINY = {"revisit_fraction": 1.0, "moved": 1, "removed": 1, "added": 1}  # tiny is 2 x 2 blocks


@pytest.fixture(scope="module")
def repeated(tmp_path_factory) -> Path:
    return write_repeated(tmp_path_factory.mktemp("rep") / "sc", "tiny", 0, changes=3,
                          scenario=ScenarioConfig(kind="change", **TINY))


def test_the_sequence_starts_with_the_extend_drive_and_untouched_means_never_changed(repeated, tmp_path):
    sc = json.loads((repeated / "scenario.json").read_text())
    assert [s["kind"] for s in sc["steps"]] == ["extend", "change", "change", "change"]
    assert [s.get("corner") for s in sc["steps"]] == [None, "sw", "se", "ne"]
    # Step 1 is the extend scenario's second drive, and the original its first.
    ext = write_scenario(tmp_path / "ext", "tiny", 0, "extend")
    for a, b in (("original", "original"), ("step1", "update")):
        np.testing.assert_array_equal(read_capture(repeated / a).poses, read_capture(ext / b).poses)
    first = {o["id"]: o for o in json.loads((repeated / "original" / "truth.json").read_text())["objects"]}
    final = json.loads((repeated / "step4" / "truth.json").read_text())["objects"]
    changed = {o["id"] for s in sc["steps"][1:] for k in ("moved", "removed", "added") for o in s["changes"][k]}
    removed = {o["id"] for s in sc["steps"][1:] for o in s["changes"]["removed"]}
    assert changed and removed
    ids = [o["id"] for o in final]
    assert len(ids) == len(set(ids)) and not removed & set(ids)
    untouched = {o["id"] for o in final if o["change"] == "none"}
    assert untouched == set(first) - changed and sc["final"]["untouched"] == len(untouched)
    for o in final:  # the untouched stand where they stood; a moved one says where it stood before
        if o["change"] == "none":
            assert o["center"] == first[o["id"]]["center"]
        if o["change"] == "moved":
            assert o["previous_centers"][0] == first[o["id"]]["center"] != o["center"]
    # Each step draws its own changes, and an added category is one the site never had.
    names = [o["name"] for s in sc["steps"][1:] for o in s["changes"]["added"]]
    assert len(names) == len(set(names)) and not set(names) & {o["name"] for o in first.values()}
    # Every drive comes after the previous one.
    stamps = [read_capture(repeated / d).stamp for d in ["original"] + [f"step{i}" for i in range(1, 5)]]
    assert all(a[-1] < b[0] for a, b in zip(stamps, stamps[1:]))


def test_the_fresh_drive_is_the_whole_route_on_the_final_site_and_must_match_it(repeated):
    scfg = ScenarioConfig(kind="change", **TINY)
    other = ScenarioConfig(kind="change", **(TINY | {"moved": 0}))
    with pytest.raises(LampError, match="not step4's"):  # other arguments: another site at the end
        write_fresh(repeated, "repeated", "tiny", 0, other)
    assert not (repeated / "fresh").exists()
    d = write_fresh(repeated, "repeated", "tiny", 0, scfg)
    fresh = json.loads((d / "truth.json").read_text())
    final = json.loads((repeated / "step4" / "truth.json").read_text())
    assert [(o["id"], o["center"]) for o in fresh["objects"]] == [(o["id"], o["center"]) for o in final["objects"]]
    sc = json.loads((repeated / "scenario.json").read_text())
    assert not {o["name"] for o in sc["final"]["removed"]} & {o["name"] for o in fresh["objects"]}
    # The preset's full route, not a revisit: as long as the first drive of the change scenario.
    full = write_scenario(repeated.parent / "full", "tiny", 0, "change", scenario=scfg)
    assert fresh["trajectory"]["length_m"] == pytest.approx(
        json.loads((full / "original" / "truth.json").read_text())["trajectory"]["length_m"], rel=0.05)
    assert (d / "map.yaml").is_file() and read_capture(d).meta["sim_config"]["seed"] == 0


def test_the_union_of_several_drives_keeps_every_view_in_order(repeated, tmp_path):
    parts = [repeated / d for d in ("original", "step1", "step2")]
    u = read_capture(bu.union_capture(*parts, out=tmp_path / "u"))
    caps = [read_capture(p) for p in parts]
    assert len(u) == sum(len(c) for c in caps) and len(set(u.ids)) == len(u)
    np.testing.assert_allclose(u.poses, np.concatenate([c.poses for c in caps]), atol=1e-9)
    assert np.all(np.diff(u.steps) >= 0) and (tmp_path / "u" / "map.yaml").is_file()


@pytest.mark.slow
def test_five_updates_in_a_row_chain_their_lineage_and_score_the_final_site(tmp_path):
    args = argparse.Namespace(work=str(tmp_path), preset="tiny", seed=0, changes=4, starts=2, per_object=1,
                              tag=None, scenario_config=json.dumps(TINY), fresh=True)
    res = bu.run_repeated(args, bu.UpdateConfig(epochs=1, min_steps=1))
    work = tmp_path / "tiny-repeated-seed0"
    chain = ["before"] + [f"updated{i}" for i in range(1, 5)]
    assert res["updates"] == 5 == res["lineage"]["updates"]
    assert res["lineage"]["parents"] == [bundle_digest(read_meta(work / d)) for d in chain]
    final = json.loads((work / "step5" / "truth.json").read_text())["objects"]
    g = res["groups"]
    assert g["untouched"]["objects"] == sum(o["change"] == "none" for o in final)
    assert g["removed"]["objects"] == len(res["rows"]["removed"]["update"]) // 2 > 0  # 2 starts x 1 phrasing
    assert len(res["untouched_sr_by_update"]) == 5 and res["untouched_sr_by_update"][-1] == g["untouched"]["update_sr"]
    assert len(read_capture(work / "union")) == sum(
        len(read_capture(work / d)) for d in ["original"] + [f"step{i}" for i in range(1, 6)])
    assert set(res["rows"]["removed"]) == {"before", "update", "rebuild", "fresh"}
    assert res["timing"]["fresh"]["poses"] == len(read_capture(work / "fresh"))
    md = bu.report_md([res], "cmd")
    assert "update 5 (change nw" in md and "untouched_sr_update_minus_rebuild" in md and "| fresh |" in md


def _repeated(seed: int, upd: list[bool], reb: list[bool], per_object: int = 2) -> dict:
    rows = lambda s: [{"object": f"o{i // per_object}", "success": v} for i, v in enumerate(s)]  # noqa: E731
    return {"scenario": "repeated", "seed": seed,
            "rows": {"untouched": {"update": rows(upd), "rebuild": rows(reb), "before": rows(reb)}},
            "checks": {"untouched_sr_update_minus_rebuild": float(np.mean(upd) - np.mean(reb))}}


def test_pooling_weighs_every_query_once_and_resamples_objects_within_each_seed():
    a = _repeated(1, [True, True, False, False], [True, False, False, False])  # +1 of 4
    b = _repeated(2, [False] * 8, [True, True] + [False] * 6)  # -2 of 8
    p = bu.pool_repeated([a, b], n_boot=500)
    assert p["queries"] == 12 and p["objects"] == 6 and p["seeds"] == [1, 2] and "fresh_sr" not in p
    assert p["update_minus_rebuild"] == pytest.approx((1 - 2) / 12)
    assert p["update_sr"] == pytest.approx(2 / 12) and p["per_seed"] == {"1": 0.25, "2": -0.25}
    lo, hi = p["ci95"]
    assert lo <= p["update_minus_rebuild"] <= hi and lo < 0 < hi
    same = bu.pool_repeated([_repeated(1, [True, False] * 3, [True, False] * 3)], n_boot=50)
    assert same["ci95"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="differ"):
        bu.pool_repeated([_repeated(1, [True] * 4, [True] * 2)])
