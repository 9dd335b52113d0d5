"""Map updates against full rebuilds (issue 27): ``lamp update`` on the simulator's update scenarios.

For each scenario (``lamp sim --scenario extend|change``, one preset and seed) it builds the map of
the first drive (``before``), updates it with the second drive (``update``) and builds the union of
both captures from scratch (``rebuild``, what a fleet does today), then asks every object's query
phrasings from the truth's starts:

* **extend**: SR on objects only the second drive saw (``area`` new) for the update and the rebuild;
  SR on objects only the first drive saw (``area`` old) for the update and the map before; the
  update's time against the rebuild's (CPU seconds of this process, one torch thread, and wall).
* **change**: moved objects: SR at their new place (update, rebuild) and the share of answers within
  the success radius of their old place; removed objects: the share answered "not on this map"
  (``found`` false) against the rate for absent categories; untouched objects: SR of the update
  against the map before.
* **repeated** (issue 27's "five updates in a row"): the first drive, then 1 + ``--changes`` updates in
  a row (the extend drive, then change revisits of each corner in turn, each drawn on the site as the
  previous drive left it, ``lamp_core.sim.scenario.simulate_repeated``), against the rebuild on the
  union of all drives, on the last truth: SR on objects no step changed (update vs rebuild, with a
  paired bootstrap interval), after each update too; moved (new place, any old place), removed,
  added; the updates' summed time against the rebuild's. Five bundle lineages chain.

Success: the goal within the truth's ``success_radius_m`` of the object's centre (floor plane). The
sensor is simulated (the simulator's semantic camera). Work files are cached under ``--work``
(delete them to redo a step). Tune on seeds 0 and 4; report on a held-out seed.

    python benchmarks/bench_update.py --preset campus --seed 1 --work /tmp/upd --out benchmarks/results/update_campus_seed1
    python benchmarks/bench_update.py --preset campus --seed 1 --scenarios repeated --work /tmp/upd \
        --out benchmarks/results/update_campus_repeated_seed1
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lamp_core.build import BuildConfig, build_map  # noqa: E402
from lamp_core.bundle import load_bundle  # noqa: E402
from lamp_core.capture import Capture, read_capture, write_capture  # noqa: E402
from lamp_core.encoders import get_encoder  # noqa: E402
from lamp_core.evaluate import truth_starts  # noqa: E402
from lamp_core.sim.scenario import ScenarioConfig, write_fresh, write_repeated, write_scenario  # noqa: E402
from lamp_core.threads import set_threads  # noqa: E402
from lamp_core.update import UpdateConfig, update_map  # noqa: E402


def union_capture(*parts: Path, out: Path) -> Path:
    """The drives as one capture (each one's steps after the previous one's; ids prefixed a, b, c, ...),
    with the first's Nav2 map."""
    caps = [read_capture(p) for p in parts]
    ca = caps[0]
    offs = np.cumsum([0] + [int(c.steps.max()) + 1 for c in caps[:-1]])
    stamps = [c.stamp for c in caps]
    stamp = np.concatenate(stamps) if all(t is not None for t in stamps) else None
    cap = Capture(site=ca.site, level=ca.level, encoder=ca.encoder, poses=np.concatenate([c.poses for c in caps]),
                  ids=[f"{chr(97 + k)}{i}" for k, c in enumerate(caps) for i in c.ids],
                  embeddings=np.concatenate([c.embeddings for c in caps]),
                  trajectory_step=np.concatenate([c.steps + o for c, o in zip(caps, offs)]), stamp=stamp,
                  frame_id=ca.frame_id, embedding_dim=ca.embedding_dim, elevation=ca.elevation, meta=dict(ca.meta))
    d = write_capture(cap, out)
    for f in ("map.yaml", "map.pgm"):
        if (parts[0] / f).is_file():
            shutil.copyfile(parts[0] / f, d / f)
    return d


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    res = fn()
    return res, {"wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - c}


def build(capture: Path, out: Path, preset: str, log: Path) -> dict:
    if (out / "bundle.json").is_file() and log.is_file():
        return json.loads(log.read_text())
    (_, rep), t = timed(lambda: build_map(read_capture(capture), BuildConfig.preset(preset), out, progress=False))
    info = {"timing": t, "stages_s": rep["timing"]["stages_s"], "nodes": rep["graph"]["nodes"],
            "poses": rep["capture"]["poses"]}
    log.write_text(json.dumps(info, indent=1))
    return info


def update(bundle: Path, capture: Path, out: Path, cfg: UpdateConfig, log: Path) -> dict:
    if (out / "bundle.json").is_file() and log.is_file():
        return json.loads(log.read_text())
    (_, rep), t = timed(lambda: update_map(bundle, read_capture(capture), out, cfg))
    info = {"timing": t, "stages_s": rep["timing"], "merge": rep["merge"], "replay": rep["replay"],
            "train": rep["train"], "nodes": rep["nodes"]}
    log.write_text(json.dumps(info, indent=1, default=float))
    return info


def ask(lamp_map, objects: list[dict], starts: list[np.ndarray], enc, R: float, per_object: int) -> list[dict]:
    """One row per (object, phrasing, start): success at ``center``, within R of ``from`` (if any), found."""
    rows = []
    for o in objects:
        for text in o["queries"][:per_object]:
            z = enc.embed_text([text])[0]
            for si, sp in enumerate(starts):
                r = lamp_map.query(z, sp)
                g = np.asarray(r.goal_pose[:2], dtype=np.float64)
                row = {"object": o["id"], "start": si, "found": bool(r.found)}
                if "center" in o:
                    row["success"] = bool(np.linalg.norm(g - np.asarray(o["center"][:2])) <= R)
                olds = o.get("previous_centers") or ([o["from"]] if "from" in o else [])
                if olds:  # within R of the place it stood before (any earlier one)
                    row["at_old_place"] = bool(min(np.linalg.norm(g - np.asarray(c[:2])) for c in olds) <= R)
                rows.append(row)
    return rows


def rate(rows: list[dict], key: str, value=True) -> float | None:
    return float(np.mean([r[key] == value for r in rows])) if rows else None


def paired_ci(a: list[dict], b: list[dict], key: str, n_boot: int = 2000, seed: int = 0) -> list[float] | None:
    """95% bootstrap interval of mean(a) - mean(b) over the same queries (resampled by object)."""
    if not a or len(a) != len(b):
        return None
    objs = sorted({r["object"] for r in a})
    by = {o: [i for i, r in enumerate(a) if r["object"] == o] for o in objs}
    da = np.array([float(r[key]) for r in a]) - np.array([float(r[key]) for r in b])
    rng = np.random.default_rng(seed)
    stats = []
    for _ in range(n_boot):
        pick = rng.choice(len(objs), len(objs))
        idx = np.concatenate([by[objs[i]] for i in pick])
        stats.append(da[idx].mean())
    return [float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))]


def fresh_map(work: Path, kind: str, args, scfg: ScenarioConfig) -> dict | None:
    """With ``--fresh``: the map built from the preset's full route driven anew on the site as the
    scenario ends (``lamp_core.sim.scenario.write_fresh``; a reference, not a fleet's update), else None."""
    if not getattr(args, "fresh", False):
        return None
    if not (work / "fresh" / "capture.json").is_file():
        write_fresh(work, kind, args.preset, args.seed, scfg)
    return build(work / "fresh", work / "fresh_map", args.preset, work / "fresh_map.json")


def run_scenario(kind: str, args, cfg: UpdateConfig) -> dict:
    work = Path(args.work) / f"{args.preset}-{kind}-seed{args.seed}"
    scfg = ScenarioConfig(kind=kind, **json.loads(args.scenario_config))
    if not (work / "scenario.json").is_file():
        write_scenario(work, args.preset, args.seed, kind, scenario=scfg)
    if not (work / "union" / "capture.json").is_file():
        union_capture(work / "original", work / "update", out=work / "union")
    t_before = build(work / "original", work / "before", args.preset, work / "before.json")
    t_rebuild = build(work / "union", work / "rebuild", args.preset, work / "rebuild.json")
    tag = args.tag or "updated"
    t_update = update(work / "before", work / "update", work / tag, cfg, work / f"{tag}.json")
    t_fresh = fresh_map(work, kind, args, scfg) if kind == "change" else None
    sc = json.loads((work / "scenario.json").read_text())
    before_t = json.loads((work / "original" / "truth.json").read_text())
    after_t = json.loads((work / "update" / "truth.json").read_text())
    R = float(after_t["success_radius_m"])
    _, starts = truth_starts(before_t, args.starts)
    enc = get_encoder(after_t["encoder"])
    maps = {name: load_bundle(work / d, evaluation=False)
            for name, d in (("before", "before"), ("update", tag), ("rebuild", "rebuild"))
            + ((("fresh", "fresh_map"),) if t_fresh else ())}
    out: dict = {"scenario": kind, "preset": args.preset, "seed": args.seed, "success_radius_m": R,
                 "starts": len(starts), "queries_per_object": args.per_object,
                 "timing": {"before": t_before, "rebuild": t_rebuild, "update": t_update}
                 | ({"fresh": t_fresh} if t_fresh else {}),
                 "update_config": {k: v for k, v in cfg.__dict__.items() if k != "merge"} | {
                     "merge": cfg.merge.__dict__}}
    q = lambda m, objs: ask(maps[m], objs, starts, enc, R, args.per_object)  # noqa: E731
    if kind == "extend":
        groups = {a: [o for o in after_t["objects"] if o["area"] == a] for a in ("new", "old", "both")}
        res = {a: {m: q(m, objs) for m in maps} for a, objs in groups.items()}
        out["groups"] = {a: {"objects": len(groups[a]), **{m: rate(res[a][m], "success") for m in maps}}
                         for a in groups}
        out["checks"] = {
            "new_area_sr_update_minus_rebuild": _diff(res["new"], "update", "rebuild"),
            "new_area_ci95": paired_ci(res["new"]["update"], res["new"]["rebuild"], "success"),
            "old_area_sr_update_minus_before": _diff(res["old"], "update", "before"),
            "old_area_ci95": paired_ci(res["old"]["update"], res["old"]["before"], "success"),
            "update_over_rebuild_cpu": t_update["timing"]["cpu_s"] / t_rebuild["timing"]["cpu_s"],
            "update_over_rebuild_wall": t_update["timing"]["wall_s"] / t_rebuild["timing"]["wall_s"]}
    else:
        ch = sc["changes"]
        moved = [{**o, "center": o["to"]} for o in ch["moved"]]
        untouched = [o for o in after_t["objects"] if o["change"] == "none"]
        removed_names = {o["name"] for o in ch["removed"]}
        absent = [a for a in after_t["absent_queries"] if a["name"] not in removed_names]
        res = {"moved": {m: q(m, moved) for m in maps}, "removed": {m: q(m, ch["removed"]) for m in maps},
               "added": {m: q(m, ch["added"]) for m in maps}, "untouched": {m: q(m, untouched) for m in maps},
               "absent": {m: q(m, absent) for m in maps}}
        out["groups"] = {
            "moved": {"objects": len(moved), **{f"{m}_sr_new_place": rate(res["moved"][m], "success") for m in maps},
                      **{f"{m}_at_old_place": rate(res["moved"][m], "at_old_place") for m in maps}},
            "removed": {"objects": len(ch["removed"]),
                        **{f"{m}_not_on_map": rate(res["removed"][m], "found", False) for m in maps}},
            "absent": {"categories": len(absent), **{f"{m}_not_on_map": rate(res["absent"][m], "found", False)
                                                     for m in maps}},
            "added": {"objects": len(ch["added"]), **{f"{m}_sr": rate(res["added"][m], "success") for m in maps}},
            "untouched": {"objects": len(untouched), **{f"{m}_sr": rate(res["untouched"][m], "success") for m in maps}}}
        g = out["groups"]
        out["checks"] = {
            "moved_sr_update_minus_rebuild": _diff(res["moved"], "update", "rebuild"),
            "moved_at_old_place_update": g["moved"]["update_at_old_place"],
            "removed_not_on_map_minus_absent_update": _sub(g["removed"]["update_not_on_map"],
                                                           g["absent"]["update_not_on_map"]),
            "untouched_sr_update_minus_before": _diff(res["untouched"], "update", "before"),
            "untouched_ci95": paired_ci(res["untouched"]["update"], res["untouched"]["before"], "success"),
            "update_over_rebuild_cpu": t_update["timing"]["cpu_s"] / t_rebuild["timing"]["cpu_s"],
            "update_over_rebuild_wall": t_update["timing"]["wall_s"] / t_rebuild["timing"]["wall_s"]}
    out["rows"] = res
    return out


REPEATED_CHANGES = {"moved": 2, "removed": 1, "added": 1}
"""Changes per change step of ``repeated`` (fewer than ``change``'s 4/3/3: at 4/3/3, four change steps
take every object the revisits re-observe on campus - 28 of seed 0's 40 - and leave 12 untouched,
mostly ones no later drive saw again; chosen from seed 0's draw, before any map was built)."""


def run_repeated(args, cfg: UpdateConfig) -> dict:
    """``before`` (the first drive), updated ``1 + changes`` times in a row (extend, then change
    revisits of each corner in turn; ``lamp_core.sim.scenario.simulate_repeated``), against the
    rebuild on the union of all drives, on the site as the last drive left it."""
    work = Path(args.work) / f"{args.preset}-repeated-seed{args.seed}"
    scfg = ScenarioConfig(kind="change", **(REPEATED_CHANGES | json.loads(args.scenario_config)))
    if not (work / "scenario.json").is_file():
        write_repeated(work, args.preset, args.seed, changes=args.changes, scenario=scfg)
    sc = json.loads((work / "scenario.json").read_text())
    n = len(sc["steps"])
    drives = [work / "original"] + [work / f"step{i}" for i in range(1, n + 1)]
    t_before = build(work / "original", work / "before", args.preset, work / "before.json")
    tag = args.tag or "updated"
    names = ["before"] + [f"{tag}{i}" for i in range(1, n + 1)]
    t_steps = [update(work / names[i - 1], drives[i], work / names[i], cfg, work / f"{names[i]}.json")
               for i in range(1, n + 1)]
    if not (work / "union" / "capture.json").is_file():
        union_capture(*drives, out=work / "union")
    t_rebuild = build(work / "union", work / "rebuild", args.preset, work / "rebuild.json")
    t_fresh = fresh_map(work, "repeated", args, scfg)
    final = json.loads((drives[-1] / "truth.json").read_text())
    R = float(final["success_radius_m"])
    _, starts = truth_starts(json.loads((drives[0] / "truth.json").read_text()), args.starts)
    enc = get_encoder(final["encoder"])
    untouched = [o for o in final["objects"] if o["change"] == "none"]
    moved = [o for o in final["objects"] if o["change"] == "moved"]
    added = [o for o in final["objects"] if o["change"] == "added"]
    removed = sc["final"]["removed"]
    removed_names = {o["name"] for o in removed}
    absent = [a for a in final["absent_queries"] if a["name"] not in removed_names]

    def rows(d: str, groups: dict[str, list[dict]]) -> dict[str, list[dict]]:
        m = load_bundle(work / d, evaluation=False)
        return {g: ask(m, objs, starts, enc, R, args.per_object) for g, objs in groups.items()}

    groups = {"untouched": untouched, "moved": moved, "removed": removed, "added": added, "absent": absent}
    res_by = {"before": rows("before", groups), "update": rows(names[-1], groups), "rebuild": rows("rebuild", groups)}
    if t_fresh:
        res_by["fresh"] = rows("fresh_map", groups)
    res = {g: {m: res_by[m][g] for m in res_by} for g in groups}
    by_step = [rate(rows(d, {"untouched": untouched})["untouched"], "success") for d in names[1:-1]]
    by_step.append(rate(res["untouched"]["update"], "success"))
    lin = json.loads((work / names[-1] / "bundle.json").read_text())["lineage"]
    cpu = sum(t["timing"]["cpu_s"] for t in t_steps)
    wall = sum(t["timing"]["wall_s"] for t in t_steps)
    out: dict = {"scenario": "repeated", "preset": args.preset, "seed": args.seed, "success_radius_m": R,
                 "starts": len(starts), "queries_per_object": args.per_object, "updates": n,
                 "steps": [{"step": s["step"], "kind": s["kind"], "corner": s.get("corner"),
                            **{k: [o["id"] for o in s["changes"][k]] for k in ("moved", "removed", "added")
                               if "changes" in s}} for s in sc["steps"]],
                 "timing": {"before": t_before, "rebuild": t_rebuild,
                            "update": {"timing": {"cpu_s": cpu, "wall_s": wall}, "nodes": t_steps[-1]["nodes"]},
                            "update_steps": t_steps} | ({"fresh": t_fresh} if t_fresh else {}),
                 "lineage": {"updates": lin["updates"], "parents": [h["parent"]["bundle_sha256"]
                                                                    for h in lin["history"]] + [
                     lin["parent"]["bundle_sha256"]]},
                 "update_config": {k: v for k, v in cfg.__dict__.items() if k != "merge"} | {
                     "merge": cfg.merge.__dict__},
                 "scenario_config": sc["config"]}
    out["groups"] = {
        "untouched": {"objects": len(untouched), **{f"{m}_sr": rate(res["untouched"][m], "success") for m in res_by}},
        "moved": {"objects": len(moved), **{f"{m}_sr_new_place": rate(res["moved"][m], "success") for m in res_by},
                  **{f"{m}_at_old_place": rate(res["moved"][m], "at_old_place") for m in res_by}},
        "removed": {"objects": len(removed), **{f"{m}_not_on_map": rate(res["removed"][m], "found", False)
                                                for m in res_by}},
        "absent": {"categories": len(absent), **{f"{m}_not_on_map": rate(res["absent"][m], "found", False)
                                                 for m in res_by}},
        "added": {"objects": len(added), **{f"{m}_sr": rate(res["added"][m], "success") for m in res_by}}}
    out["untouched_sr_by_update"] = by_step
    g = out["groups"]
    out["checks"] = {
        "untouched_sr_update_minus_rebuild": _diff(res["untouched"], "update", "rebuild"),
        "untouched_ci95_vs_rebuild": paired_ci(res["untouched"]["update"], res["untouched"]["rebuild"], "success"),
        "untouched_sr_update_minus_before": _diff(res["untouched"], "update", "before"),
        "untouched_ci95_vs_before": paired_ci(res["untouched"]["update"], res["untouched"]["before"], "success"),
        "moved_sr_update_minus_rebuild": _diff(res["moved"], "update", "rebuild"),
        "moved_at_old_place_update": g["moved"]["update_at_old_place"],
        "removed_not_on_map_minus_absent_update": _sub(g["removed"]["update_not_on_map"],
                                                       g["absent"]["update_not_on_map"]),
        "updates_over_rebuild_cpu": cpu / t_rebuild["timing"]["cpu_s"],
        "updates_over_rebuild_wall": wall / t_rebuild["timing"]["wall_s"]}
    out["rows"] = res
    return out


def pool_repeated(results: list[dict], n_boot: int = 2000, seed: int = 0) -> dict:
    """Untouched SR of several seeds' ``repeated`` results pooled (every query once), and the 95%
    bootstrap interval of update − rebuild resampling objects within each seed (paired)."""
    parts, maps = [], [m for m in ("before", "update", "rebuild", "fresh")
                       if all(m in r["rows"]["untouched"] for r in results)]
    for r in results:
        a, b = r["rows"]["untouched"]["update"], r["rows"]["untouched"]["rebuild"]
        if len(a) != len(b) or [x["object"] for x in a] != [x["object"] for x in b]:
            raise ValueError(f"seed {r['seed']}: the update's and the rebuild's untouched rows differ")
        objs = sorted({x["object"] for x in a})
        by = [np.array([i for i, x in enumerate(a) if x["object"] == o]) for o in objs]
        parts.append((by, np.array([float(x["success"]) - float(y["success"]) for x, y in zip(a, b)])))
    rng = np.random.default_rng(seed)
    stats = []
    for _ in range(n_boot):
        idx = [(d, np.concatenate([by[i] for i in rng.choice(len(by), len(by))])) for by, d in parts]
        stats.append(sum(d[i].sum() for d, i in idx) / sum(len(i) for _, i in idx))
    rows = {m: [x for r in results for x in r["rows"]["untouched"][m]] for m in maps}
    return {"seeds": [r["seed"] for r in results], "objects": sum(len(by) for by, _ in parts),
            "queries": len(rows["update"]), **{f"{m}_sr": rate(rows[m], "success") for m in maps},
            "per_seed": {str(r["seed"]): r["checks"]["untouched_sr_update_minus_rebuild"] for r in results},
            "update_minus_rebuild": _diff(rows, "update", "rebuild"),
            "ci95": [float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))]}


def _sub(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def _diff(res: dict, a: str, b: str) -> float | None:
    return _sub(rate(res[a], "success"), rate(res[b], "success"))


def _f(v, pct=False) -> str:
    if v is None:
        return "—"
    if isinstance(v, list):
        return "[" + ", ".join(_f(x, pct) for x in v) + "]"
    return f"{100 * v:+.1f} pp" if pct else f"{v:.3f}"


def _cell(v) -> str:
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_cell(x)}" for k, x in v.items())
    if isinstance(v, list) and v and all(isinstance(x, int) for x in v):
        return ", ".join(map(str, v))
    return _f(v) if isinstance(v, (float, list)) or v is None else str(v)


def report_md(results: list[dict], cmd: str) -> str:
    lines = ["# Map updates against full rebuilds (issue 27)", "",
             f"`{cmd}`", "",
             "Simulated sites (the simulator's semantic camera, not real images). One torch thread; CPU seconds "
             "are this process's (the machine is shared, so wall seconds move with its load).", ""]
    for r in results:
        t = r["timing"]
        lines += [f"## {r['scenario']} — {r['preset']} seed {r['seed']}", "",
                  f"success radius {r['success_radius_m']} m, {r['starts']} starts x {r['queries_per_object']} "
                  f"phrasings per object", "",
                  "| map | CPU s | wall s | nodes |", "|---|---|---|---|"]
        for m in ("before", "rebuild", "update", "fresh")[:3 + ("fresh" in t)]:
            lines.append(f"| {m} | {t[m]['timing']['cpu_s']:.1f} | {t[m]['timing']['wall_s']:.1f} | {t[m]['nodes']} |")
        for i, (st, ts) in enumerate(zip(r.get("steps", []), t.get("update_steps", []))):
            what = st["kind"] + (f" {st['corner']}: moved {len(st['moved'])}, removed {len(st['removed'])}, "
                                 f"added {len(st['added'])}" if st["kind"] == "change" else "")
            sr = r["untouched_sr_by_update"][i]
            lines.append(f"| update {i + 1} ({what}; untouched SR {sr:.3f}) | {ts['timing']['cpu_s']:.1f} | "
                         f"{ts['timing']['wall_s']:.1f} | {ts['nodes']} |")
        for g, vals in r["groups"].items():
            lines += ["", "| group | " + " | ".join(vals) + " |", "|---" * (len(vals) + 1) + "|"]
            cols = [f"{v:.3f}" if isinstance(v, float) else ("—" if v is None else str(v)) for v in vals.values()]
            lines.append(f"| {g} | " + " | ".join(cols) + " |")
        lines += ["", "| check | value |", "|---|---|"]
        for k, v in r["checks"].items():
            lines.append(f"| {k} | {_f(v)} |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="campus")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenarios", nargs="+", default=["extend", "change"], choices=["extend", "change", "repeated"])
    p.add_argument("--changes", type=int, default=4, help="repeated: change steps after the extend (5 updates)")
    p.add_argument("--fresh", action="store_true",
                   help="change, repeated: also a map built from the full route driven anew on the final site "
                        "(a reference: what a map that never saw the removed objects answers)")
    p.add_argument("--work", help="work dir (required unless --pool)")
    p.add_argument("--out", required=True, help="results path without extension (.md and .json are written)")
    p.add_argument("--starts", type=int, default=3)
    p.add_argument("--per-object", type=int, default=2)
    p.add_argument("--tag", default=None, help="name of the updated bundle in the work dir (tuning variants)")
    p.add_argument("--update", default="{}", help="UpdateConfig fields as JSON (tuning on seed 0 only)")
    p.add_argument("--scenario-config", default="{}",
                   help="ScenarioConfig fields as JSON, e.g. '{\"revisit_fraction\": 1.0}' on tiny (2 x 2 blocks)")
    p.add_argument("--pool", nargs="+", default=None, metavar="RESULTS_JSON",
                   help="pool the untouched rows of these repeated results (one per seed) and write --out; no run")
    args = p.parse_args()
    if args.pool:
        res = [r for f in args.pool for r in json.loads(Path(f).read_text())["results"] if r["scenario"] == "repeated"]
        pooled = pool_repeated(res)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = "python benchmarks/bench_update.py " + " ".join(sys.argv[1:])
        out.with_suffix(".json").write_text(json.dumps({"command": cmd, "pooled": pooled}, indent=1))
        out.with_suffix(".md").write_text(
            f"# Five updates in a row, untouched objects, pooled\n\n`{cmd}`\n\n| measure | value |\n|---|---|\n"
            + "".join(f"| {k} | {_cell(v)} |\n" for k, v in pooled.items()))
        print(out.with_suffix(".md").read_text())
        return 0
    if not args.work:
        p.error("--work is required (unless --pool)")
    set_threads("bench", 1)
    cfg = UpdateConfig(**json.loads(args.update))
    results = [run_repeated(args, cfg) if k == "repeated" else run_scenario(k, args, cfg) for k in args.scenarios]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = "python benchmarks/bench_update.py " + " ".join(sys.argv[1:])
    out.with_suffix(".json").write_text(json.dumps({"command": cmd, "results": results}, indent=1, default=float))
    out.with_suffix(".md").write_text(report_md(results, cmd))
    print(report_md(results, cmd))
    return 0


if __name__ == "__main__":
    sys.exit(main())
