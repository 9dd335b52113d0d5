"""The vMF mixture head on one seed: field-only success (keyframes off) for C = 1, 2, 3 components.

One simulated site (choose on the tuning seeds 0 and 4; held-out seeds 1-3 only to confirm a choice
made there; pool seeds with ``benchmarks/field_mixture_pool.py``), the bench's own
machinery (``lamp_core.bench.run.SeedRun``: the bench preset's build, queries, starts and scoring,
so a row here is the row ``lamp bench paper`` would give on this seed): for each component count C
the campus build with ``field_overrides.components = C`` is built once (or taken from ``--bundle``),
then asked every present query (each object's first two phrasings x the preset's starts) and every
absent one, as

- field only: ``PlannerConfig(keyframes=False)``, the keyframe memory neither loaded nor charged
  (the bench's "without the keyframe memory" row); for C > 1 at each ``--min-weights`` (components
  below that weight do not score, ``lamp_core.mixture.scoring_directions``);
- field only, ``--headings`` evenly spaced coarse headings (finer than the rig's 4);
- the default map (field + keyframe memory);

beside the dense node map (every capture pose's embedding). Success easy / hard = large / small
objects within the truth's radius, as in the reports.

A build is ``C`` (the preset's training, early stopping included) or ``C:nostop`` (the same with
``patience = None``: every planned epoch, the best held-out epoch's weights), so that a C-component
build can be compared with a one-component one trained for as many epochs. Each row after the first
build's is paired with the same row of the first build (and with the dense node map): the SR
difference over the same queries with two 95% bootstrap intervals, queries resampled (the bench's
``paired_difference``) and objects resampled (a query's starts and phrasings share its object, so
this is the honest one). Every build's resident memory (``LampMap.resident_breakdown`` after a
query) and bytes at rest (``served_bytes``) are recorded.

    python benchmarks/field_mixture.py --capture CAP --work /tmp/fm --components 1,1:nostop,2:nostop --name campus_seed0

Without ``--capture`` the bench's own capture of ``--preset``/``--seed`` is simulated (cached under
``--work``).

Writes ``benchmarks/results/field_mixture_<name>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _sr(rows: list[dict], cls: str | None) -> float:
    r = [x["success"] for x in rows if cls is None or x["size_class"] == cls]
    return float(np.mean(r)) if r else float("nan")


def parse_build(token: str) -> tuple[int, bool]:
    """``"C"`` or ``"C:nostop"`` as ``(components, early_stop)``."""
    c, _, mode = token.strip().partition(":")
    if not c.isdigit() or int(c) < 1 or mode not in ("", "nostop"):
        raise ValueError(f"build {token!r}: expected C or C:nostop with C >= 1")
    return int(c), mode == ""


def build_label(c: int, early_stop: bool, tag: str = "") -> str:
    return f"C={c}" + ("" if early_stop else " no early stop") + (f", {tag}" if tag else "")


def build_overrides(c: int, early_stop: bool, extra: dict) -> dict:
    """The bench build overrides of one build: ``extra`` with ``components`` (C > 1) and ``patience``."""
    build = dict(extra)
    if c > 1:
        build["field_overrides"] = {**extra.get("field_overrides", {}), "components": c}
    if not early_stop:
        build["patience"] = None
    return build


def paired(a: list[dict], b: list[dict], cls: str | None, n: int = 2000, seed: int = 0) -> dict | None:
    """SR(a) - SR(b) over the same present queries (rows in the same order) of size class ``cls``
    (None: all), with 95% percentile bootstrap intervals (:func:`paired_groups`). None when the rows
    do not align."""
    g = aligned(a, b, cls)
    return None if g is None else paired_groups([g], n, seed)


def aligned(a: list[dict], b: list[dict], cls: str | None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(success differences, object ids)`` of the queries of class ``cls`` that rows ``a`` and ``b``
    share in the same order (None when they do not align)."""
    keep = [i for i, r in enumerate(a) if cls is None or r["size_class"] == cls]
    if len(a) != len(b) or not keep or any(a[i]["object"] != b[i]["object"] for i in keep):
        return None
    return (np.array([float(a[i]["success"]) - float(b[i]["success"]) for i in keep]),
            np.array([str(a[i]["object"]) for i in keep]))


def paired_groups(groups: list[tuple[np.ndarray, np.ndarray]], n: int = 2000, seed: int = 0) -> dict:
    """The pooled mean of per-query differences ``groups`` (one ``(diffs, object ids)`` per seed) with
    95% percentile bootstrap intervals: ``ci_queries`` resampling queries within each seed,
    ``ci_objects`` resampling objects within each seed (each with all its queries: queries of one
    object are not independent)."""
    rng = np.random.default_rng(seed)
    total = sum(len(d) for d, _ in groups)
    q = np.zeros(n)
    o_sum, o_cnt = np.zeros(n), np.zeros(n)
    names_all = 0
    for d, objs in groups:
        q += d[rng.integers(0, len(d), size=(n, len(d)))].sum(1)
        names = sorted(set(objs))
        names_all += len(names)
        sums = np.array([d[objs == o].sum() for o in names])
        counts = np.array([(objs == o).sum() for o in names])
        pick = rng.integers(0, len(names), size=(n, len(names)))
        o_sum += sums[pick].sum(1)
        o_cnt += counts[pick].sum(1)
    q /= total
    o = o_sum / o_cnt
    return {"diff": float(np.concatenate([d for d, _ in groups]).mean()), "n": int(total), "objects": names_all,
            "ci_queries": [float(np.quantile(q, 0.025)), float(np.quantile(q, 0.975))],
            "ci_objects": [float(np.quantile(o, 0.025)), float(np.quantile(o, 0.975))]}


def memory_of(bundle: Path, z: np.ndarray, start: np.ndarray) -> dict:
    """A fresh load of ``bundle`` (the default planner: field + keyframes) after one query: its
    resident bytes by part (``LampMap.resident_breakdown``) and its bytes at rest (``served_bytes``)."""
    # lamp_core (and torch) only where a build is measured: field_mixture_pool.py and the tests import
    # this module's helpers without them (module doc of main's imports).
    from lamp_core.bundle import load_bundle

    lm = load_bundle(bundle)
    lm.query(z, start)
    res = lm.resident_breakdown()
    served = int(lm.meta.get("served_bytes") or 0)
    return {"served_bytes": served, "resident": res,
            "resident_over_served": res["total"] / served if served else None}


def output_args(ap: argparse.ArgumentParser) -> None:
    """The arguments every per-seed script of these results takes: the name, torch threads, where to write."""
    ap.add_argument("--name", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks" / "results")


def seed_run(preset: str, seed: int, work: Path, capture: Path | None, threads: int = 1):
    """The bench's ``SeedRun`` of ``preset``/``seed`` under ``work`` (torch on ``threads`` threads);
    with ``capture``: that capture (linked as ``work/capture``), not a fresh simulation."""
    # torch and lamp_core are imported here, not at the top: field_mixture_pool.py and the tests import
    # this module's helpers (paired differences, parsing) without paying for torch.
    import torch

    torch.set_num_threads(threads)
    from lamp_core.bench import run as bench_run
    from lamp_core.bench.config import BENCH_PRESETS

    work.mkdir(parents=True, exist_ok=True)
    if capture is not None:
        cap = work / "capture"
        if not cap.exists():
            cap.symlink_to(capture.resolve())
        bench_run.cached_site = lambda *a, **k: cap  # the given capture, not a fresh simulation
    return bench_run.SeedRun(BENCH_PRESETS[preset], seed, work, progress=False)


def seed_doc(sr, preset: str, seed: int, capture: Path | None, **extra) -> dict:
    """The result document's head for one seed: sizes, and the present queries in the order asked."""
    return {"preset": preset, "seed": seed, "capture": str(capture or sr.cap_dir), **extra,
            "present_queries": len(sr.present) * len(sr.start_poses), "absent_queries": len(sr.z_absent),
            "success_radius_m": float(sr.truth["success_radius_m"]), "rows": [], "memory": [], "paired": [],
            "queries": [{"object": obj["id"], "size_class": obj["size_class"]}
                        for obj, _ in sr.present for _ in sr.start_poses]}


def asked_row(sr, method, info: dict, **fields) -> tuple[dict, list[dict]]:
    """``(row, present answers)``: ``method`` asked every query of ``sr``; the row holds ``fields``,
    SR easy / hard / all, the absent-target figures, bytes at rest, seconds and each query's success."""
    from lamp_core.bench.report import _absent_stats  # late, as in seed_run: the tests import this module without torch

    t = time.perf_counter()
    rows, absent, _ = sr.ask(method)
    ab = _absent_stats(rows, absent)
    row = {**fields, "sr_easy": _sr(rows, "large"), "sr_hard": _sr(rows, "small"), "sr_all": _sr(rows, None),
           "bytes_at_rest": info.get("bytes_at_rest"), "auc_score": ab["auc"],
           "auc_confidence": ab["auc_confidence"], "found_present": ab["found_present"],
           "rejected_absent": ab["rejected_absent"], "ask_s": time.perf_counter() - t,
           "success": [int(r["success"]) for r in rows]}
    print(json.dumps({k: v for k, v in row.items() if k != "success"}), flush=True)
    return row, rows


def add_paired(doc: dict, name: str, label: str, ref: str, rows: list[dict], ref_rows: list[dict] | None) -> None:
    """Append to ``doc["paired"]`` row ``name`` of build ``label`` minus ``ref``'s answers (easy, hard, all)."""
    if ref_rows is None:
        return
    pd = {sub: paired(rows, ref_rows, cls) for sub, cls in (("easy", "large"), ("hard", "small"), ("all", None))}
    doc["paired"].append({"row": name, "build": label, "minus": ref, **pd})


def write_doc(doc: dict, out_dir: Path, name: str, script: str, argv: list[str] | None, t0: float,
              md_of=None) -> None:
    """Stamp ``doc`` (seconds since ``t0``, commit, load, command) and write ``field_mixture_<name>.json``
    and its markdown (``md_of(doc)``, default :func:`render`) under ``out_dir``."""
    doc["seconds"] = time.perf_counter() - t0
    doc["commit"] = _commit()
    doc["load_avg"] = list(os.getloadavg())
    doc["command"] = f"python {script} " + " ".join(argv if argv is not None else sys.argv[1:])
    out_dir.mkdir(parents=True, exist_ok=True)
    base = out_dir / f"field_mixture_{name}"
    base.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    base.with_suffix(".md").write_text((md_of or render)(doc))
    print(f"wrote {base}.json/.md ({doc['seconds']:.0f} s)")


SEED_KINDS = {0: "tuning seed", 4: "tuning seed", 1: "held-out seed", 2: "held-out seed", 3: "held-out seed"}


def _f(x, fmt: str) -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else fmt.format(x)


def _pd(p: dict | None) -> str:
    if p is None:
        return "—"
    lo, hi = p["ci_objects"]
    return f"{p['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def render(doc: dict) -> str:
    """The markdown report of a result document."""
    kind = SEED_KINDS.get(doc["seed"], "seed")
    lines = [f"# vMF mixture head — `{doc['preset']}` seed {doc['seed']} ({kind})", "",
             f"{doc['present_queries']} present queries, {doc['absent_queries']} absent; success within "
             f"{doc['success_radius_m']:g} m. Command: `{doc.get('command', '')}`. Build extras: "
             f"`{json.dumps(doc['build_extra'])}`. Commit {doc.get('commit') or '?'}; load average at the end "
             f"{_f(doc.get('load_avg') and doc['load_avg'][0], '{:.1f}')} (1 min); {_f(doc.get('seconds'), '{:.0f}')} s.", "",
             "| row | build | min weight | epochs (best) | bytes at rest | planner RAM | val NLL | SR easy | SR hard | "
             "AUC (score) | found present | rejected absent |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:
        ep = f"{r['epochs_run']} ({r['best_epoch']})" if r.get("epochs_run") else "—"
        lines.append(f"| {r['row']} | {r.get('build') or '—'} | {_f(r.get('min_weight'), '{:g}')} | {ep} | "
                     f"{_f(r['bytes_at_rest'] and r['bytes_at_rest'] / 1e6, '{:.2f} MB')} | "
                     f"{_f(r.get('coarse_cache_bytes') and r['coarse_cache_bytes'] / 1e6, '{:.1f} MB')} | "
                     f"{_f(r.get('val_nll'), '{:.1f}')} | {r['sr_easy']:.1%} | {r['sr_hard']:.1%} | "
                     f"{_f(r['auc_score'], '{:.3f}')} | {_f(r['found_present'], '{:.1%}')} | "
                     f"{_f(r['rejected_absent'], '{:.1%}')} |")
    if doc.get("paired"):
        lines += ["", "Paired SR differences over the same queries (row's build minus the reference), 95% bootstrap "
                  "interval resampling objects (each object with all its phrasings and starts):", "",
                  "| row | build | minus | easy | hard | all |", "|---|---|---|---|---|---|"]
        for p in doc["paired"]:
            lines.append(f"| {p['row']} | {p['build']} | {p['minus']} | {_pd(p['easy'])} | {_pd(p['hard'])} | "
                         f"{_pd(p['all'])} |")
    if doc.get("memory"):
        lines += ["", "Memory of the default map (field + keyframes), a fresh load after one query "
                  "(`LampMap.resident_breakdown`):", "",
                  "| build | at rest (served) | resident | of which planner | coarse index | resident / at rest |",
                  "|---|---:|---:|---:|---:|---:|"]
        for m in doc["memory"]:
            r = m["resident"]
            lines.append(f"| {m['build']} | {m['served_bytes'] / 1e6:.2f} MB | {r['total'] / 1e6:.2f} MB | "
                         f"{r['planner'] / 1e6:.2f} MB | {r['coarse_index'] / 1e6:.2f} MB | "
                         f"{_f(m['resident_over_served'], '{:.2f}')}x |")
    return "\n".join(lines) + "\n"


def _commit() -> str | None:
    import subprocess

    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path, default=None,
                    help="simulated capture (with truth.json); default: the bench's capture of --preset/--seed, "
                         "simulated under --work/cache")
    ap.add_argument("--preset", default="campus", help="bench preset (its build and query counts)")
    ap.add_argument("--seed", type=int, default=0,
                    help="the seed the capture was simulated with (with --capture: recorded only)")
    ap.add_argument("--work", type=Path, required=True, help="where the builds go")
    ap.add_argument("--components", default="1,2,3",
                    help="builds, comma-separated: C (the preset's training) or C:nostop (no early stopping)")
    ap.add_argument("--bundle", action="append", default=[], metavar="C[:nostop]=DIR",
                    help="an already built bundle of that build")
    ap.add_argument("--min-weights", default="0,0.05,0.15",
                    help="scoring min weights of the field-only row (C > 1); the first for the other rows")
    ap.add_argument("--headings", type=int, default=8)
    ap.add_argument("--build-extra", default="{}", help="JSON of further build overrides for every build")
    ap.add_argument("--tag", default="", help="appended to every build's label (e.g. what --build-extra changes), so "
                                              "its rows pool beside the same seed's untagged ones")
    ap.add_argument("--no-dense", action="store_true", help="skip the dense node map row")
    ap.add_argument("--minor-penalties", default="",
                    help="field-only and default rows (C > 1) scoring a pose by max(dominant cos, best minor cos - penalty) "
                         "for each of these penalties (comma-separated; the planner's coarse scores patched here)")
    ap.add_argument("--rows", default="field,headings,default", help="which of field,headings,default,fine to ask")
    output_args(ap)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    sr = seed_run(args.preset, args.seed, args.work, args.capture, args.threads)
    from lamp_core.baselines import ram_nbytes  # lamp_core after seed_run set torch's threads
    from lamp_core.bench.config import Variant, canonical
    from lamp_core.bundle import load_bundle

    builds = [parse_build(b) for b in args.components.split(",")]
    given = {parse_build(k): Path(v) for k, v in (b.split("=", 1) for b in args.bundle)}
    extra = json.loads(args.build_extra)
    mws = [float(w) for w in args.min_weights.split(",")]
    doc = seed_doc(sr, args.preset, args.seed, args.capture, build_extra=extra,
                   builds=[build_label(*b, args.tag) for b in builds])
    answers: dict[tuple[str, str], list[dict]] = {}  # (row, build label) -> present rows

    def record(name: str, c: int | None, method, info: dict, label: str | None = None, **kw) -> None:
        row, rows = asked_row(sr, method, info, row=name, build=label, components=c, **kw)
        if kw.get("min_weight") in (None, mws[0]) and "minor_penalty" not in kw:
            answers.setdefault((name, label or name), rows)
        doc["rows"].append(row)

    dense = Variant("Node dense (every capture pose)", "main", "node", baseline={"nodes": "dense"})
    for bi, (c, early) in enumerate(builds):
        label = build_label(c, early, args.tag)
        build = build_overrides(c, early, extra)
        if (c, early) in given:
            sr._maps[canonical(build)] = load_bundle(given[c, early])
            sr.builds[canonical(build)] = {"build": build, "bundle": str(given[c, early]), "build_s": None,
                                           "cached": True}
        t = time.perf_counter()
        m = sr.lamp_map(build)
        built = sr.builds[canonical(build)]
        tr = m.meta.get("training") or {}
        print(f"{label}: bundle {built['bundle']} "
              f"({'given' if (c, early) in given else f'{time.perf_counter() - t:.0f} s'})", flush=True)
        field_info = {"build_s": built.get("build_s"), "bundle": built["bundle"],
                      "val_mean_cos": tr.get("val_mean_cos"), "val_nll": tr.get("val_nll"),
                      "epochs_run": tr.get("epochs_run"), "best_epoch": tr.get("best_epoch"),
                      "stop_reason": tr.get("stop_reason")}
        if bi == 0 and not args.no_dense:
            nm, info = sr.prepare(dense, {}, {}, {})
            record(dense.name, None, nm, info)
        variants = [("field only", {"keyframes": False}, ("keyframes",)),
                    (f"field only, {args.headings} coarse headings", {"keyframes": False,
                                                                     "coarse_headings": args.headings}, ("keyframes",)),
                    ("default map (field + keyframes)", {}, ()),
                    ("field only, paper's fine stage (sampled + 15 Adam steps, λ 5/m)",
                     {"keyframes": False, "fine": True, "refine_steps": 15, "lambda_dist": 5.0}, ("keyframes",))]
        keep = dict(zip(("field", "headings", "default", "fine"), variants))
        variants = [keep[r] for r in args.rows.split(",")]
        for name, planner, wo in variants:
            v = Variant(name, "coarse", "implicit", planner=planner, without=wo)
            lm, info = sr.prepare(v, build, {}, planner)
            pl = lm.planner
            cache_b = int(ram_nbytes(pl))  # everything the planner holds to answer (caches, field, graph)
            for mw in (mws if c > 1 and name == "field only" else [mws[0]] if c > 1 else [None]):
                if mw is not None:
                    pl.set_mixture(mw)
                record(name, c, lm, info, label, min_weight=mw, coarse_cache_bytes=cache_b, **field_info)
            if c > 1 and args.minor_penalties and "headings" not in name:
                mix = []
                for poses in (pl.heading_poses, pl.sup_poses):
                    mu, _, w = pl.field.predict_mixture(poses.reshape(-1, 7))
                    dom = w == w.max(1, keepdims=True)
                    mix.append((mu.reshape(*poses.shape[:2], *mu.shape[1:]), dom.reshape(*poses.shape[:2], -1)))
                for pen in (float(x) for x in args.minor_penalties.split(",")):
                    def scores(Z, pen=pen):
                        out = []
                        for mu, dom in mix:
                            sc = (mu.reshape(-1, mu.shape[-1]) @ Z).reshape(*mu.shape[:-1], *Z.shape[1:])
                            off = np.where(dom, 0.0, -pen).astype(np.float32)
                            out.append((sc + (off[..., None] if Z.ndim == 2 else off)).max(axis=2))
                        return out[0], out[1]
                    pl._coarse_scores = scores
                    record(f"{name}, minor component penalty {pen:g}", c, lm, info, label, min_weight=0.0,
                           coarse_cache_bytes=cache_b, minor_penalty=pen, **field_info)
                del pl._coarse_scores
        doc["memory"].append({"build": label, **memory_of(Path(built["bundle"]), sr.z_present[0], sr.start_poses[0])})
        print(json.dumps(doc["memory"][-1]), flush=True)
    first = build_label(*builds[0], args.tag)
    for (name, label), rows in answers.items():
        refs = [(first, answers.get((name, first)))] if label != first and name != dense.name else []
        if name != dense.name and (dense.name, dense.name) in answers:
            refs.append((dense.name, answers[dense.name, dense.name]))
        for ref, rb in refs:
            add_paired(doc, name, label, ref, rows, rb)
    write_doc(doc, args.out_dir, args.name, "benchmarks/field_mixture.py", argv, t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
