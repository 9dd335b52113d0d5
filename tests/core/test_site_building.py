"""The ``building`` simulator preset (3 indoor levels, a lift, a stair core) and the CLI on it."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from lamp_core.capture import read_capture
from lamp_core.site import load_site_file
from lamp_core.sim import write_sim
from lamp_core.sim.building import INDOOR_LARGE, INDOOR_SMALL, read_site_truth


@pytest.fixture(scope="module")
def building(tmp_path_factory):
    return write_sim(tmp_path_factory.mktemp("building") / "sim", preset="building", seed=3)


def test_building_writes_a_capture_per_level_and_the_site_file(building):
    spec = load_site_file(building)
    assert spec.level_names_by_elevation() == ["L1", "L2", "L3"]
    assert [spec.levels[lv].elevation for lv in ("L1", "L2", "L3")] == [0.0, 4.0, 8.0]
    (lift,) = spec.lifts
    assert lift.levels == ("L1", "L2", "L3") and len({(d.x, d.y) for d in lift.doors.values()}) == 1  # lines up
    assert [(s.ends[0].level, s.ends[1].level) for s in spec.stairs] == [("L1", "L2"), ("L2", "L3")]
    site_truth, levels = read_site_truth(building / "truth.json")
    for lv in spec.levels:
        cap = read_capture(building / lv)
        assert cap.site == spec.site and cap.level == lv and cap.elevation == spec.levels[lv].elevation
        assert np.allclose(cap.poses[:, 2], cap.elevation + 1.2)  # cameras at the level's camera height
        assert cap.meta["simulated"] is True
        # The robot rides the lift: every level's drive starts and ends at the lift door.
        door = lift.doors[lv].xy
        steps = cap.poses[:: 4, :2]
        assert np.linalg.norm(steps[0] - door) < 1.0 and np.linalg.norm(steps[-1] - door) < 1.5
        assert all(o["center"][2] > cap.elevation for o in levels[lv]["objects"])
        assert (building / lv / "map.yaml").is_file()
    kinds = Counter(o["name"] for o in site_truth["objects"])
    on_two = {k for k, n in kinds.items() if n == 2}
    assert on_two and any(n == 1 for n in kinds.values()) and max(kinds.values()) == 2
    names = {c.name for c in INDOOR_LARGE + INDOOR_SMALL}
    assert set(kinds) <= names
    by_level = {lv: {o["name"] for o in levels[lv]["objects"]} for lv in levels}
    for k in on_two:
        assert sum(k in s for s in by_level.values()) == 2
    # Stamps run on across levels (the ride between them).
    stamps = [read_capture(building / lv).stamp for lv in ("L1", "L2", "L3")]
    assert stamps[0].max() < stamps[1].min() and stamps[1].max() < stamps[2].min()


@pytest.mark.slow
def test_lamp_build_query_and_eval_on_the_building(building, tmp_path):
    def lamp(*args):
        out = subprocess.run([sys.executable, "-m", "lamp_core.cli", *args, "--threads", "1"], capture_output=True,
                             text=True, timeout=900)
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout

    built = json.loads(lamp("build", str(building), "--out", str(tmp_path / "bundles"), "--quiet"))
    assert set(built["levels"]) == {"L1", "L2", "L3"}
    spec = load_site_file(tmp_path / "bundles")
    assert all((tmp_path / "bundles" / spec.levels[lv].bundle / "bundle.json").is_file() for lv in spec.levels)
    site_truth, levels = read_site_truth(building / "truth.json")
    # A large kind on L3 only, asked from L1: the goal is on L3 and the route rides the lift.
    by_level = Counter(o["name"] for o in site_truth["objects"])
    target = next(o for o in site_truth["objects"] if o["level"] == "L3" and o["size_class"] == "large"
                  and by_level[o["name"]] == 1)
    x, y, z, yaw = levels["L1"]["starts"][0]
    a = json.loads(lamp("query", str(tmp_path / "bundles"), "--text", target["sensor_description"], "--level", "L1",
                        "--start", f"{x},{y},{z},{yaw}", "--compact"))
    assert a["level_name"] == "L3" and [lg["level_name"] for lg in a["legs"]][0] == "L1"
    assert a["transitions"] and a["transitions"][-1]["to_level"] == "L3"
    rep = json.loads(lamp("eval", str(tmp_path / "bundles"), "--truth", str(building / "truth.json"), "--json",
                          "--queries-per-object", "1", "--starts", "1"))
    large = rep["groups"]["large"]
    assert large["same"]["n"] > 0 and large["cross"]["n"] > 0
    assert large["cross"]["level_correct"] >= 0.6  # far above chance (1/3) even on 1 phrasing x 1 start
    assert rep["latency_ms"]["ratio"] > 0
