"""How well can *any* map tell absent targets from present ones on the simulated sites? An oracle bound.

The oracle knows the exact sensor description of every object placed on the site (ground truth no
map holds) and sees it without noise, mixture or occlusion: a query's score is its best cosine to
those descriptions (the text encoder's own similarity). Present queries are each object's first
two phrasings, absent ones the truth file's ``absent_queries`` (catalogue categories not placed),
as in ``lamp bench paper``. Any map's detector sees a noisier version of the same similarities,
so the oracle's ROC bounds what a threshold on match quality can reach here.

    python benchmarks/absent_ceiling.py --capture CAP [--capture CAP ...] --name sim

Writes ``benchmarks/results/absent_ceiling_<name>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path, action="append", required=True, help="simulated capture with truth.json")
    ap.add_argument("--name", required=True)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    from calibrate_found import absent_queries, roc

    from lamp_core.bench.report import auc
    from lamp_core.encoders import get_encoder

    rows = []
    for cap in args.capture:
        truth = json.loads((cap / "truth.json").read_text())
        enc = get_encoder(json.loads((cap / "capture.json").read_text())["encoder"])
        desc = enc.embed_text([o["sensor_description"] for o in truth["objects"]])  # [O, d]
        pres = enc.embed_text([q for o in truth["objects"] for q in o["queries"][:2]])
        own = np.repeat(np.arange(len(truth["objects"])), [len(o["queries"][:2]) for o in truth["objects"]])
        absn = enc.embed_text(absent_queries(truth))
        sp, sa = (pres @ desc.T).max(1), (absn @ desc.T).max(1)
        curve = roc(sp, sa)
        best = max(curve, key=lambda c: min(c[1], c[2]))  # the threshold of the best balanced rates
        at90 = max((c[2] for c in curve if c[1] >= 0.9), default=0.0)  # rejection while accepting ≥ 90%
        rows.append({"capture": str(cap), "site": truth.get("site"), "seed": truth.get("seed"),
                     "present": len(sp), "absent": len(sa), "auc": auc(sp, sa),
                     "own_description_is_best": float((((pres @ desc.T).argmax(1)) == own).mean()),
                     "mean_present": float(sp.mean()), "mean_absent": float(sa.mean()),
                     "balanced": {"threshold": best[0], "accept_present": best[1], "reject_absent": best[2]},
                     "reject_at_accept_90": at90})
        r = rows[-1]
        print(f"{r['site']} seed {r['seed']}: AUC {r['auc']:.3f}, best balanced accept {best[1]:.2f} / reject "
              f"{best[2]:.2f}, reject at 90% accept {at90:.2f}", flush=True)

    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"absent_ceiling_{args.name}.json").write_text(json.dumps({"rows": rows}, indent=2))
    lines = ["# \"Not on this map\": the oracle bound on the simulated sites", "",
             "Score of a query: its best cosine (MiniLM, the simulator's encoder) to the sensor descriptions of the "
             "objects placed on the site — ground truth no map holds, seen without noise, mixture or occlusion. "
             "Present: each object's first two phrasings; absent: the catalogue categories not placed (as `lamp bench "
             "paper`). Any map sees a noisier version of these similarities.", "",
             "| site | seed | present / absent | oracle AUC | mean best cosine, present / absent | own description "
             "ranks first | best balanced: accept / reject | reject while accepting 90% |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        b = r["balanced"]
        lines.append(f"| {r['site']} | {r['seed']} | {r['present']} / {r['absent']} | {r['auc']:.3f} | "
                     f"{r['mean_present']:.3f} / {r['mean_absent']:.3f} | {r['own_description_is_best']:.0%} | "
                     f"{b['accept_present']:.0%} / {b['reject_absent']:.0%} | {r['reject_at_accept_90']:.0%} |")
    (args.out_dir / f"absent_ceiling_{args.name}.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out_dir / f'absent_ceiling_{args.name}.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
