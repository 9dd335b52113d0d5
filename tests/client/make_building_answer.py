"""Writes ``data/building_answer.json``: a real three-leg answer of the ``building`` demo, for the
walker and lamp_nav2 tests (not a test; rerun it when the answer shape changes, ~5 min on 2 cores):

    OMP_NUM_THREADS=1 python tests/client/make_building_answer.py [WORKDIR]

The building (``lamp sim --preset building --seed 3``, built with ``--preset tiny``) with its lift
cut to L1-L2 and only the L2-L3 stairs kept, so that a goal on L3 asked from L1 rides the lift to L2 and climbs the stairs to L3
(``allow_stairs``): three legs, two transitions of two kinds.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

import yaml

OUT = Path(__file__).resolve().parent / "data" / "building_answer.json"


def lamp(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "lamp_core.cli", *args, "--threads", "1"], capture_output=True,
                         text=True, timeout=1800)
    if out.returncode:
        raise SystemExit(out.stderr[-3000:])
    return out.stdout


def main(work: Path) -> None:
    from lamp_core.sim import read_site_truth

    sim, bundles = work / "sim", work / "bundles"
    if not (bundles / "site.yaml").is_file():
        lamp("sim", "--preset", "building", "--seed", "3", "--out", str(sim))
        lamp("build", str(sim), "--out", str(bundles), "--preset", "tiny", "--quiet")
    doc = yaml.safe_load((bundles / "site.yaml").read_text())
    (lift,) = doc["lifts"]
    lift["levels"] = ["L1", "L2"]
    lift["doors"] = {lv: lift["doors"][lv] for lv in ("L1", "L2")}
    doc["stairs"] = [s for s in doc["stairs"] if {e["level"] for e in s["ends"]} == {"L2", "L3"}]
    (bundles / "site.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    site_truth, levels = read_site_truth(sim / "truth.json")
    kinds = Counter(o["name"] for o in site_truth["objects"])
    target = next(o for o in site_truth["objects"]
                  if o["level"] == "L3" and o["size_class"] == "large" and kinds[o["name"]] == 1)
    x, y, z, yaw = levels["L1"]["starts"][0]
    answer = json.loads(lamp("query", str(bundles), "--text", target["sensor_description"], "--level", "L1",
                             "--start", f"{x},{y},{z},{yaw}", "--options", json.dumps({"allow_stairs": True}),
                             "--compact"))
    legs = [lg["level_name"] for lg in answer["legs"]]
    if legs != ["L1", "L2", "L3"]:
        raise SystemExit(f"expected legs L1, L2, L3; got {legs}")
    answer["_generated"] = {"by": "tests/client/make_building_answer.py", "target": target["name"],
                            "start": [x, y, z, yaw]}
    OUT.write_text(json.dumps(answer) + "\n")
    print(f"{OUT}: {OUT.stat().st_size} bytes, legs {legs}, "
          f"transitions {[(t['type'], t['from_level'], t['to_level']) for t in answer['transitions']]}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp()))
