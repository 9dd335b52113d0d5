"""``lamp bench paper --preset P --seeds 1,2,3 [--out DIR]``."""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

from .. import presets
from ..errors import ConfigError
from .config import GROUPS


def _seeds(s: str) -> list[int]:
    try:
        seeds = [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--seeds {s!r}: expected comma-separated integers such as 1,2,3", pointer="seeds") from None
    if not seeds or any(x < 0 for x in seeds):
        raise ConfigError(f"--seeds {s!r}: expected one or more integers >= 0", pointer="seeds")
    return seeds


def cmd_bench_paper(args) -> int:
    from .config import BENCH_PRESETS, GROUPS, default_variants, load_variants
    from .report import write_report
    from .run import run_bench

    preset = BENCH_PRESETS[args.preset]
    if args.groups:
        groups = tuple(g.strip() for g in args.groups.split(",") if g.strip())
        bad = [g for g in groups if g not in GROUPS]
        if bad:
            raise ConfigError(f"--groups: unknown {bad}; choose from {', '.join(GROUPS)}", pointer="groups")
        preset = replace(preset, groups=groups)
    if args.starts is not None:
        preset = replace(preset, starts=args.starts)
    if args.queries_per_object is not None:
        preset = replace(preset, queries_per_object=args.queries_per_object)
    if args.retrain_seeds is not None:
        preset = replace(preset, retrain_seeds=args.retrain_seeds or None)
    if args.no_object_grid:
        preset = replace(preset, object_grid=False)
    if args.vocabulary != "tuning":
        preset = replace(preset, vocabulary=args.vocabulary)
    variants = default_variants(preset)
    if args.extra_variants:
        variants += load_variants(args.extra_variants)
    out = Path(args.out or f"bench-{args.preset}")
    cache = Path(args.cache or os.environ.get("LAMP_BENCH_CACHE") or Path.home() / ".cache" / "lamp" / "bench")
    t = time.perf_counter()
    doc = run_bench(preset, _seeds(args.seeds), cache=cache, variants=variants, progress=not args.quiet,
                    threads=args.threads)
    doc["preset"] = args.preset
    doc["found_thresholds"] = _thresholds(args.found_thresholds, args.preset)
    written = write_report(doc, out, plots=not args.no_plots)
    print(json.dumps({"report": str(written["report"]), "results": str(written["results"]),
                      "plots": [str(p) for k, p in written.items() if k not in ("report", "results")],
                      "wall_s": round(time.perf_counter() - t, 1)}))
    return 0


def _thresholds(arg: str | None, preset: str):
    """The baselines' 'found' calibration: ``arg`` a thresholds file, ``none``, or None for the
    committed one of ``preset`` (``lamp_core.bench.found``)."""
    from .found import THRESHOLDS_FILE, load_thresholds

    if arg == "none":
        return None
    path = Path(arg) if arg else THRESHOLDS_FILE
    if arg and not path.is_file():
        raise ConfigError(f"--found-thresholds {arg}: no such file", pointer="found_thresholds")
    return load_thresholds(preset, path)


def _read_results(path: str) -> tuple[Path, dict]:
    p = Path(path)
    p = p / "results.json" if p.is_dir() else p
    try:
        return p, json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: cannot read a results document: {e}", pointer="results") from None


def cmd_bench_report(args) -> int:
    """Write the report again from a results.json (the tables, plots and claims of the current
    report code; the baselines' 'found' calibration as given)."""
    from .report import write_report

    p, doc = _read_results(args.results)
    doc.pop("aggregate", None)
    doc["found_thresholds"] = _thresholds(args.found_thresholds, doc["preset"])
    if args.note:
        doc["note"] = args.note
    written = write_report(doc, Path(args.out) if args.out else p.parent, plots=not args.no_plots)
    print(json.dumps({"report": str(written["report"]), "results": str(written["results"])}))
    return 0


def merge_results(docs: list[dict]) -> dict:
    """One results document from runs of the same preset on different seeds (or different tables
    of the same seeds): variants, per-seed results and seed facts joined; a seed run twice for the
    same variant is refused. ``source`` lists each run's commit; ``wall_s`` is their sum."""
    if not docs:
        raise ConfigError("give at least one results document", pointer="results")
    first = docs[0]
    for d in docs[1:]:
        for f in ("preset", "format"):
            if d.get(f) != first.get(f):
                raise ConfigError(f"cannot merge results of different {f}: {d.get(f)!r} and {first.get(f)!r}",
                                  pointer=f)
        for f in ("vocabulary", "queries_per_object", "starts", "absent_starts"):
            if d["bench_preset"].get(f) != first["bench_preset"].get(f):
                raise ConfigError(f"cannot merge results of different bench_preset.{f}", pointer=f)
    out = {k: v for k, v in first.items() if k != "aggregate"}
    out["variants"], out["results"], out["seed_info"] = [], {}, {}
    seen = set()
    for d in docs:
        for v in d["variants"]:
            if (v["name"], v["key"]) not in seen:
                seen.add((v["name"], v["key"]))
                out["variants"].append(v)
        for k, r in d["results"].items():
            per = out["results"].setdefault(k, {"per_seed": {}})["per_seed"]
            dup = set(per) & set(r["per_seed"])
            if dup:
                raise ConfigError(f"seed(s) {sorted(dup)} of one variant in two results documents", pointer="results")
            per.update(r["per_seed"])
        out["seed_info"].update(d["seed_info"])
        for k, f in d.get("figures", {}).items():
            out.setdefault("figures", {}).setdefault(k, f)
    out["seeds"] = sorted({int(s) for d in docs for s in d["seeds"]})
    out["bench_preset"] = {**first["bench_preset"],
                           "groups": list(dict.fromkeys(g for d in docs for g in d["bench_preset"]["groups"]))}
    out["wall_s"] = sum(float(d.get("wall_s", 0.0)) for d in docs)
    out["source"] = {"commit": first.get("source", {}).get("commit"),
                     "dirty": any((d.get("source") or {}).get("dirty") for d in docs),
                     "runs": [{"seeds": d["seeds"], "groups": d["bench_preset"]["groups"], **(d.get("source") or {}),
                               "wall_s": d.get("wall_s"), "created": d.get("created")} for d in docs]}
    return out


def cmd_bench_merge(args) -> int:
    """Join results.json files of one preset (seeds run apart) and write their report."""
    from .report import write_report

    docs = [_read_results(r)[1] for r in args.results]
    doc = merge_results(docs)
    doc["found_thresholds"] = _thresholds(args.found_thresholds, doc["preset"])
    if args.note:
        doc["note"] = args.note
    written = write_report(doc, Path(args.out), plots=not args.no_plots)
    print(json.dumps({"report": str(written["report"]), "results": str(written["results"]), "seeds": doc["seeds"]}))
    return 0


def cmd_bench_calibrate_found(args) -> int:
    """Fit the baselines' 'found' thresholds on a results.json of the tuning seeds."""
    from .found import THRESHOLDS_FILE, calibrate, write_thresholds
    from .report import TUNING_SEEDS

    doc = merge_results([_read_results(r)[1] for r in args.results])
    bad = [s for s in doc["seeds"] if int(s) not in TUNING_SEEDS]
    if bad:
        raise ConfigError(f"seeds {bad} are not tuning seeds {list(TUNING_SEEDS)}: calibrate on those only",
                          pointer="seeds")
    entry = calibrate(doc, commit=(doc.get("source") or {}).get("commit"))
    path = write_thresholds(entry, Path(args.into) if args.into else THRESHOLDS_FILE)
    print(json.dumps({"thresholds": str(path), "preset": entry["preset"],
                      "rows": {k: v["threshold"] for k, v in entry["rows"].items()}}, ensure_ascii=False))
    return 0


def add_bench_subparser(sub) -> None:

    b = sub.add_parser("bench", help="benchmarks (simulated sites)")
    bs = b.add_subparsers(dest="bench_command", required=True)
    p = bs.add_parser("paper", help="the paper's comparisons: grid/node baselines, node selection, ablations, seeds",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default="tiny", choices=presets.names("bench"), help=presets.describe("bench"))
    p.add_argument("--seeds", default="1,2,3", help="simulator seeds of the sites (seeds 0 and 4 are for tuning; 1-3 held out, 5-7 fresh)")
    p.add_argument("--out", default=None, help="output directory (default: bench-<preset>)")
    p.add_argument("--cache", default=None,
                   help="cache of sites and builds (default: $LAMP_BENCH_CACHE or ~/.cache/lamp/bench)")
    p.add_argument("--groups", default=None, help=f"comma-separated subset of {','.join(GROUPS)}")
    p.add_argument("--starts", type=int, default=None, help="starts per present query (default: the preset's)")
    p.add_argument("--queries-per-object", type=int, default=None, help="phrasings per object (default: the preset's)")
    p.add_argument("--retrain-seeds", type=int, default=None,
                   help="run the rows that retrain the field on the first N seeds only (0: all; default: the preset's)")
    p.add_argument("--vocabulary", default="tuning", choices=("tuning", "heldout"),
                   help="query phrasings of the sites: the catalogue's (tuning) or the held-out set (other "
                        "words for the same categories, plus new categories the sites place)")
    p.add_argument("--no-object-grid", action="store_true",
                   help="leave out the 'Grid (per-object, depth)' rows (the grid that splats each visible "
                        "object's embedding at its range)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch intra-op threads (overrides LAMP_TORCH_THREADS; default: the cores available)")
    p.add_argument("--extra-variants", default=None,
                   help="JSON file: a list of extra rows, each {name, group, kind[, planner, build, sampling, baseline]}")
    p.add_argument("--found-thresholds", default=None,
                   help="the baselines' 'found' calibration file ('none': no detector; default: the committed "
                        "lamp_core/bench/found_thresholds.json, the preset's entry)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_bench_paper)
    r = bs.add_parser("report", help="write a report again from its results.json")
    r.add_argument("results", help="results.json or the directory holding it")
    r.add_argument("--out", default=None, help="output directory (default: the results' directory)")
    r.add_argument("--found-thresholds", default=None, help="as for `lamp bench paper`")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--note", default=None, help="a paragraph printed under the report's header")
    r.set_defaults(func=cmd_bench_report)
    m = bs.add_parser("merge", help="join results.json files of one preset (seeds run apart) into one report")
    m.add_argument("results", nargs="+", help="results.json files (or their directories)")
    m.add_argument("--out", required=True, help="output directory")
    m.add_argument("--found-thresholds", default=None, help="as for `lamp bench paper`")
    m.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    m.add_argument("--note", default=None, help="a paragraph printed under the report's header")
    m.set_defaults(func=cmd_bench_merge)
    c = bs.add_parser("calibrate-found", help="fit the baselines' 'found' thresholds on a tuning-seed results.json")
    c.add_argument("results", nargs="+",
                   help="results.json files (or directories) of `lamp bench paper --seeds 0,4 --groups main` "
                        "(seeds run apart are joined)")
    c.add_argument("--into", default=None, help="thresholds file to merge into (default: the committed one)")
    c.set_defaults(func=cmd_bench_calibrate_found)
