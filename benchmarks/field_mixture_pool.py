"""Pool ``benchmarks/field_mixture.py`` results over seeds: SR per row and build, paired differences.

Each input is one seed's ``field_mixture_<name>.json``. A row (e.g. "field only") of a build (e.g.
"C=2") is pooled over every seed that has it (SR = mean over all their queries; each seed asks as
many). Each build's row is paired with the first build's same row and with the dense node map, over
the same queries, with 95% bootstrap intervals resampling objects within each seed
(``field_mixture.paired_groups``). The issue's field-only goal is checked against the dense node
map: bytes at rest at most 1/10 of its, SR hard at least its, SR easy within 0.02.

    python benchmarks/field_mixture_pool.py R1.json R2.json R3.json --name campus_heldout

Writes ``benchmarks/results/field_mixture_<name>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from field_mixture import _f, _pd, paired_groups  # noqa: E402

DENSE = "Node dense (every capture pose)"
CLASSES = (("easy", "large"), ("hard", "small"), ("all", None))


def queries_of(doc: dict, queries_per_object: int | None = None, starts: int | None = None) -> list[dict]:
    """``[{"object", "size_class"}]`` of a result's present queries in the order asked: its own
    ``queries``, else rebuilt from the capture's truth.json (objects x phrasings x starts)."""
    if doc.get("queries"):
        return doc["queries"]
    if queries_per_object is None or starts is None:
        from lamp_core.bench.config import BENCH_PRESETS  # late: pooling reads JSON; the bench's presets only when a result lacks its queries

        bp = BENCH_PRESETS[doc["preset"]]
        queries_per_object, starts = bp.queries_per_object, bp.starts
    truth = json.loads((Path(doc["capture"]) / "truth.json").read_text())
    out = [{"object": o["id"], "size_class": o["size_class"]} for o in truth["objects"]
           for _ in o["queries"][:queries_per_object] for _ in range(starts)]
    if len(out) != doc["present_queries"]:
        raise ValueError(f"seed {doc['seed']}: {len(out)} queries rebuilt from truth.json, {doc['present_queries']} asked")
    return out


def pool(docs: list[dict], queries: list[list[dict]], n: int = 2000, also: tuple[str, ...] = ()) -> dict:
    """The pooled document of per-seed results ``docs`` with their present ``queries``; every row is
    paired with the first build's same row, with each build of ``also`` (its same row) and with the
    dense node map."""
    per: dict[tuple[str, str], dict[int, dict]] = {}  # (row, build) -> seed -> row
    for doc, qs in zip(docs, queries):
        for r in doc["rows"]:
            if "success" not in r or r.get("minor_penalty") is not None:
                continue
            key = (r["row"], r.get("build") or r["row"])
            if len(r["success"]) != len(qs):
                raise ValueError(f"seed {doc['seed']}, {key}: {len(r['success'])} answers, {len(qs)} queries")
            per.setdefault(key, {}).setdefault(doc["seed"], r)
    seeds = list(dict.fromkeys(d["seed"] for d in docs))  # a seed's builds may come in several results
    qmap: dict[int, list[dict]] = {}
    for d, q in zip(docs, queries):
        if qmap.setdefault(d["seed"], q) != q:
            raise ValueError(f"seed {d['seed']}: two results asked different queries")
    first = docs[0]["builds"][0]
    out: dict = {"seeds": seeds, "commits": sorted({d.get("commit") or "?" for d in docs}), "rows": [], "paired": []}
    for key, by_seed in per.items():
        row = {"row": key[0], "build": key[1] if key[1] != key[0] else None, "seeds": sorted(by_seed)}
        for sub, cls in CLASSES:
            v = [s for sd in sorted(by_seed) for s, q in zip(by_seed[sd]["success"], qmap[sd])
                 if cls is None or q["size_class"] == cls]
            row[f"sr_{sub}"] = float(np.mean(v)) if v else float("nan")
            row[f"sr_{sub}_per_seed"] = {str(sd): by_seed[sd][f"sr_{sub}"] for sd in sorted(by_seed)}
        row["bytes_at_rest"] = float(np.mean([r["bytes_at_rest"] for r in by_seed.values() if r.get("bytes_at_rest")]
                                             or [np.nan]))
        out["rows"].append(row)
    for (name, label), by_seed in per.items():
        if name == DENSE:
            continue
        refs = [(ref, per.get((name, ref))) for ref in dict.fromkeys((first, *also)) if ref != label] + \
            [(DENSE, per.get((DENSE, DENSE)))]
        for ref, rb in refs:
            if rb is None:
                continue
            common = [sd for sd in seeds if sd in by_seed and sd in rb]
            pd: dict = {"row": name, "build": label, "minus": ref, "seeds": common}
            for sub, cls in CLASSES:
                groups = []
                for sd in common:
                    qs = qmap[sd]
                    keep = [i for i, q in enumerate(qs) if cls is None or q["size_class"] == cls]
                    a, b = by_seed[sd]["success"], rb[sd]["success"]
                    groups.append((np.array([float(a[i]) - float(b[i]) for i in keep]),
                                   np.array([str(qs[i]["object"]) for i in keep])))
                pd[sub] = paired_groups(groups, n) if groups else None
            out["paired"].append(pd)
    dense = next((r for r in out["rows"] if r["row"] == DENSE), None)
    if dense is not None:
        out["field_only_goal"] = []
        for r in out["rows"]:
            if r["row"] != "field only":
                continue
            out["field_only_goal"].append({
                "build": r["build"], "bytes_ratio": r["bytes_at_rest"] / dense["bytes_at_rest"],
                "hard_minus_dense": r["sr_hard"] - dense["sr_hard"], "easy_minus_dense": r["sr_easy"] - dense["sr_easy"],
                "met": bool(r["bytes_at_rest"] <= dense["bytes_at_rest"] / 10 and r["sr_hard"] >= dense["sr_hard"]
                            and r["sr_easy"] >= dense["sr_easy"] - 0.02 - 1e-9)})
    return out


def render(doc: dict, sources: list[str]) -> str:
    seeds = ", ".join(str(s) for s in doc["seeds"])
    lines = [f"# vMF mixture head pooled over seeds {seeds}", "",
             f"From {', '.join(f'`{s}`' for s in sources)} (commits {', '.join(doc['commits'])}). SR pooled over "
             "every query of every seed; paired differences over the same queries, 95% bootstrap interval "
             "resampling objects within each seed.", "",
             "| row | build | SR easy | SR hard | SR all | per seed easy / hard | bytes at rest |",
             "|---|---|---:|---:|---:|---|---:|"]
    for r in doc["rows"]:
        ps = "; ".join(f"{sd}: {r['sr_easy_per_seed'][sd]:.3f} / {r['sr_hard_per_seed'][sd]:.3f}"
                       for sd in r["sr_easy_per_seed"])
        lines.append(f"| {r['row']} | {r['build'] or '—'} | {r['sr_easy']:.3f} | {r['sr_hard']:.3f} | "
                     f"{r['sr_all']:.3f} | {ps} | {_f(r['bytes_at_rest'] / 1e6, '{:.2f} MB')} |")
    lines += ["", "| row | build | minus | easy | hard | all |", "|---|---|---|---|---|---|"]
    for p in doc["paired"]:
        lines.append(f"| {p['row']} | {p['build']} | {p['minus']} | {_pd(p['easy'])} | {_pd(p['hard'])} | "
                     f"{_pd(p['all'])} |")
    if doc.get("field_only_goal"):
        lines += ["", "Field-only goal (bytes at rest <= 1/10 of the dense node map's, SR hard >= its, SR easy "
                  "within 0.02 of it):", "", "| build | bytes / dense | hard - dense | easy - dense | met |",
                  "|---|---:|---:|---:|---|"]
        for g in doc["field_only_goal"]:
            lines.append(f"| {g['build']} | {g['bytes_ratio']:.3f} | {g['hard_minus_dense']:+.3f} | "
                         f"{g['easy_minus_dense']:+.3f} | {'yes' if g['met'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", nargs="+", type=Path, help="field_mixture_<name>.json of each seed")
    ap.add_argument("--name", required=True)
    ap.add_argument("--also-minus", action="append", default=[], metavar="BUILD",
                    help="pair every row with this build's same row too (besides the first build's)")
    ap.add_argument("--out-dir", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    docs = [json.loads(p.read_text()) for p in args.results]
    doc = pool(docs, [queries_of(d) for d in docs], also=tuple(args.also_minus))
    args.out_dir.mkdir(parents=True, exist_ok=True)
    base = args.out_dir / f"field_mixture_{args.name}"
    base.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    base.with_suffix(".md").write_text(render(doc, [p.name for p in args.results]))
    print(f"wrote {base}.json/.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
