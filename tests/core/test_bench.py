"""The paper benchmark (lamp_core.bench): variants, samplers, absent targets, the report writer."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lamp_core.bench.config import BENCH_PRESETS, GROUPS, SAMPLERS, Variant, default_variants
from lamp_core.bench.report import GROUP_TITLES, aggregate, auc, bootstrap_ci, write_report
from lamp_core.bench.run import build_config, normalise, reweighted, variant_key
from lamp_core.bundle import PART_ROLES
from lamp_core.build import BuildConfig


def test_absent_queries_are_for_things_not_on_the_site(tiny_site):
    from lamp_core.sim import CATALOGUE

    truth = tiny_site["truth"]
    absent = truth["absent_queries"]
    placed = {o["name"] for o in truth["objects"]}
    cats = {c.name: c for c in CATALOGUE}
    assert 10 <= sum(len(a["queries"]) for a in absent) <= 60
    for a in absent:
        assert a["name"] not in placed
        assert a["queries"] == list(cats[a["name"]].queries)  # phrased as the catalogue's real queries
    assert len({a["id"] for a in absent}) == len(absent)


def test_equal_configurations_are_one_variant():
    base = BuildConfig.preset("tiny")
    same = [Variant("a", "main", "implicit"), Variant("b", "fine", "implicit", planner={"lambda_dist": 5.0}),
            Variant("c", "prior", "implicit", build={"prior_scaling": "kappa_over_d"}),
            Variant("d", "samplers", "implicit", sampling={"method": "lamp", "weights": (1.0, 1.0, 0.5)})]
    assert len({variant_key(v, base) for v in same}) == 1
    other = Variant("e", "fine", "implicit", planner={"lambda_dist": 1.0})
    assert variant_key(other, base) != variant_key(same[0], base)
    vs = default_variants(BENCH_PRESETS["tiny"])
    assert {v.group for v in vs} == set(GROUPS)
    cfg = build_config(base, {"prior_scaling": "none", "field_preset": "tiny"})
    assert cfg.train.prior_scaling == "none" and cfg.field_preset == "tiny"
    with pytest.raises(Exception, match="unknown build override"):
        build_config(base, {"nope": 1})


def test_samplers_return_the_requested_count_and_a_connected_graph(tiny_site):
    from lamp_core.bundle import load_bundle
    from lamp_core.capture import read_capture
    from lamp_core.graph import build_graph
    from lamp_core.sampling import SamplingConfig, compute_scores, sample_graph

    cap = read_capture(tiny_site["capture"])
    m = load_bundle(tiny_site["bundle"])
    full = build_graph(cap.poses, cap.steps).largest_component()
    scores = compute_scores(full, m.field, SamplingConfig())
    for name, over in SAMPLERS:
        cfg = SamplingConfig(**{**over, "n_nodes": 90})
        g = sample_graph(full, None, cfg, scores=reweighted(scores, cfg.weights))
        assert g.num_nodes == 90, name
        assert g.is_connected(), name
    w = (1.0, 0.0, 0.5)
    np.testing.assert_allclose(reweighted(scores, w)["total"],
                               compute_scores(full, m.field, SamplingConfig(weights=w))["total"], atol=1e-9)


def _fixture_doc() -> dict:
    """A results document as run_bench writes it: every default variant, two seeds, made-up rows."""
    preset = BENCH_PRESETS["tiny"]
    base = BuildConfig.preset(preset.build_preset)
    variants = default_variants(preset)
    keys = [variant_key(v, base) for v in variants]
    results = {}
    for i, k in enumerate(dict.fromkeys(keys)):
        per = {}
        for seed in ("1", "2"):
            rows = [{"object": f"obj-{j}", "size_class": "large" if j % 2 else "small", "start": 0, "query": j,
                     "text": f"q{j}", "success": bool((j + i + int(seed)) % 3), "spl": 0.5, "dist": 3.0 + j % 4,
                     "length": 20.0, "score": 0.5 + 0.01 * j, "found": True, "confidence": 0.8, "ms": 1.0 + i}
                    for j in range(8)]
            absent = [{"absent": j, "name": "x", "text": "t", "start": 0, "score": 0.4 + 0.01 * j, "found": j % 2 == 0,
                       "confidence": 0.3, "ms": 1.0} for j in range(5)]
            per[seed] = {"rows": rows, "absent": absent, "bytes_at_rest": int(1e6 * (i + 1)), "resident_bytes": 1000,
                         "ram_bytes": int(3e6 * (i + 1)),
                         "prepare_s": 0.1, "nodes": 100, "queries_s": 0.1,
                         **({"cells": 500, "cell_m": 2.0} if '"grid"' in k else {})}
        results[k] = {"per_seed": per}
    main = [k for v, k in zip(variants, keys) if v.group == "main"]
    paths = [{"query": 0, "text": "q0", "object": "obj-0", "goal": [10.0, 10.0], "path": [[0, 0], [10, 10]],
              "success": True, "map": [[1.0, 2.0, 0.3], [5.0, 5.0, 0.6]]}]
    figures = {k: {"seed": 1, "paths": paths} for k in main}
    figures["_site"] = {"seed": 1, "obstacles": [[20, 20, 30, 30]], "traversal": [[0, 0], [50, 50]],
                        "nodes": [[0, 0]], "objects": [{"id": "obj-0", "name": "bench", "center": [12.0, 9.0]}],
                        "texts": ["q0"], "start": [0.0, 0.0], "bounds": {"min": [0, 0], "max": [60, 60]}}
    info = {"timing": {"site_s": 1.0, "text_embed_ms_per_query": 2.0, "total_s": 10.0},
            "builds": [{"build": {}, "bundle": "b", "build_s": None, "cached": True},
                       {"build": {"prior_scaling": "none"}, "bundle": "c", "build_s": 5.0, "cached": False}],
            "capture_poses": 100, "full_graph_nodes": 50, "present_queries": 8, "absent_queries": 5}
    return {"format": "lamp-bench-paper/1", "preset": "tiny", "bench_preset": preset.to_dict(), "seeds": [1, 2],
            "machine": {"cpu": "test cpu", "cores": 2, "torch": "x", "torch_threads": 1},
            "variants": [{**v.to_dict(), "key": k} for v, k in zip(variants, keys)], "results": results,
            "seed_info": {"1": info, "2": info}, "figures": figures, "success_radius_m": 8.0, "wall_s": 60.0,
            "created": "2026-01-01T00:00:00Z"}


def test_report_writer_produces_every_table(tmp_path):
    doc = _fixture_doc()
    written = write_report(doc, tmp_path)
    md = (tmp_path / "report.md").read_text()
    for title in ["## Main comparison", "per seed:", "## Memory at rest and in RAM", "## Node selection", "## Absent targets", "## Stages",
                  *(f"## {GROUP_TITLES[g]}" for g in GROUPS if g not in ("main", "samplers"))]:
        assert title in md, title
    for v in doc["variants"]:
        assert v["name"] in md, v["name"]
    for name, _ in SAMPLERS:
        assert f"| {name} |" in md
    assert (tmp_path / "success_vs_memory.png").stat().st_size > 1000
    assert (tmp_path / "topdown_0.png").stat().st_size > 1000
    out = json.loads(written["results"].read_text())
    agg = out["aggregate"]
    k = doc["variants"][0]["key"]
    per = doc["results"][k]["per_seed"]
    want = np.mean([np.mean([r["success"] for r in p["rows"]]) for p in per.values()])
    assert agg[k]["all"]["success_rate"]["mean"] == pytest.approx(want)
    assert agg[k]["all"]["success_rate"]["n"] == 2
    assert agg[k]["absent"]["auc"]["mean"] is not None
    assert agg[k]["absent"]["rejected_absent"]["mean"] == pytest.approx(0.4)
    assert f"{agg[k]['all']['success_rate']['mean']:.2f} ± " in md
    # RAM at query time beside the bytes at rest, in the main table and the ablation tables.
    assert agg[k]["ram_bytes"]["mean"] == 3e6 and agg[k]["bytes_at_rest"]["mean"] == 1e6
    assert md.count("| At rest (MB) | RAM at query (MB) |") == 1 + sum(
        any(v["group"] == g for v in doc["variants"]) for g in GROUPS if g not in ("main", "samplers"))
    assert "| 1 | 3 | 0.001 |" in md  # row 0: at rest, RAM, caches (MB)
    assert aggregate(doc).keys() == agg.keys()


def test_paired_difference_over_the_same_queries():
    from lamp_core.bench.report import claims_table, paired_difference

    doc = _fixture_doc()
    a, b = doc["variants"][0]["key"], doc["variants"][4]["key"]
    d = paired_difference(doc, a, b, "all", n=300)
    want = np.mean([float(x["success"]) - float(y["success"]) for s in ("1", "2")
                    for x, y in zip(doc["results"][a]["per_seed"][s]["rows"], doc["results"][b]["per_seed"][s]["rows"])])
    assert d["diff"] == pytest.approx(want) and d["n"] == 16 and d["ci"][0] <= d["diff"] <= d["ci"][1]
    lines = claims_table(doc)
    assert len(lines) == 2 + 5 and all(ln.split("|")[-3].strip() in ("yes", "no", "tie") for ln in lines[2:])


def test_extra_variants_from_a_file(tmp_path):
    from lamp_core.bench.config import load_variants
    from lamp_core.errors import ConfigError

    f = tmp_path / "v.json"
    f.write_text(json.dumps([{"name": "λ 2", "group": "fine", "kind": "implicit", "planner": {"lambda_dist": 2.0}}]))
    (v,) = load_variants(f)
    assert v.planner == {"lambda_dist": 2.0} and v.group == "fine"
    f.write_text(json.dumps([{"name": "x", "group": "nope", "kind": "implicit"}]))
    with pytest.raises(ConfigError, match="entry 0"):
        load_variants(f)
    f.write_text(json.dumps([{"name": "x", "group": "fine", "kind": "implicit", "colour": 1}]))
    with pytest.raises(ConfigError, match="unknown field"):
        load_variants(f)


def test_auc_and_bootstrap():
    assert auc([2, 3], [0, 1]) == 1.0 and auc([0, 1], [2, 3]) == 0.0 and auc([1], [1]) == 0.5
    lo, hi = bootstrap_ci([np.array([1, 0] * 50), np.array([1] * 100)], 500)
    assert lo < 0.75 < hi and hi - lo < 0.2


@pytest.fixture(scope="module")
def seed_run(tiny_site, tmp_path_factory):
    """A SeedRun on the session's tiny site and bundle (no simulation or training here)."""
    import lamp_core.bench.run as run_mod

    mp = pytest.MonkeyPatch()
    mp.setattr(run_mod, "cached_site", lambda cache, preset, seed, *_: tiny_site["capture"])
    mp.setattr(run_mod, "cached_bundle", lambda cache, cap, cap_dir, cfg, progress: (tiny_site["bundle"], None))
    run = run_mod.SeedRun(BENCH_PRESETS["tiny"], 0, tmp_path_factory.mktemp("bench-cache"), progress=False)
    yield run
    mp.undo()


def test_seed_run_prepares_every_kind_and_asks_every_query(seed_run):
    from lamp_core.bench.run import implicit_bytes

    run = seed_run
    assert run.graph({}, {"n_nodes": 60}).num_nodes == 60 and run.graph({}, {"n_nodes": 90}).num_nodes == 90
    target = implicit_bytes(run.lamp_map({}))
    nm, info = run.prepare(Variant("n", "main", "node", baseline={"nodes": "memory", "select": "lamp"}), {}, {}, {})
    # fp16 vectors: within one node of the target, or every node of the full graph when all fit (tiny site).
    assert info["bytes_at_rest"] <= target
    assert target < info["bytes_at_rest"] + run.dim * 2 + 400 or info["nodes"] == run.full.num_nodes
    assert info["precision"] == "fp16" and nm.nbytes() == nm.stored_vectors().nbytes == info["nodes"] * run.dim * 2
    n32, i32 = run.prepare(Variant("n", "main", "node", baseline={"nodes": "memory", "select": "lamp",
                                                                  "precision": "fp32"}), {}, {}, {})
    assert i32["bytes_at_rest"] <= target < i32["bytes_at_rest"] + run.dim * 4 + 400
    assert i32["nodes"] < info["nodes"]  # fp32 vectors: fewer nodes fit in the same bytes
    gm, info = run.prepare(Variant("g", "main", "grid", baseline={"cell_m": "memory"}), {}, {}, {})
    assert 0 <= target - info["bytes_at_rest"] < gm.cell_bytes()
    lm, info = run.prepare(Variant("i", "main", "implicit"), {}, {}, {"fine": False})
    assert info["bytes_at_rest"] == target and not lm.planner_config.fine
    # RAM at query time: the planner's caches of the field, its weights and graph; the baselines' vectors.
    import torch

    from lamp_core.baselines import ram_nbytes, resident_nbytes

    pl = lm.planner
    w = sum(t.numel() * t.element_size() for t in (*pl.field.parameters(), *pl.field.buffers()))
    assert ram_nbytes(pl) >= (pl.index.nbytes() + pl.kf_emb.nbytes + pl.graph.poses.nbytes + w)
    assert ram_nbytes(pl) > resident_nbytes(pl) > 0 and isinstance(pl.field, torch.nn.Module)
    assert nm.ram_nbytes() >= nm.emb.nbytes + nm.row_node.nbytes and gm.ram_nbytes() >= gm.emb.nbytes + gm.cells.nbytes
    # The paper's LAMP: no keyframe memory, no site atoms (neither loaded nor charged), nodes only.
    from lamp_core.bench.config import PAPER_LAMP

    pv = next(v for v in default_variants(BENCH_PRESETS["tiny"]) if v.name == PAPER_LAMP)
    sizes = run.lamp_map({}).meta["sizes"]
    kept = sum(int(n) for f, n in sizes.items() if PART_ROLES.get(f) in ("keyframes", "atoms"))
    pm, pinfo = run.prepare(pv, {}, {}, normalise(pv, run.base_cfg)[2])
    assert pinfo["bytes_at_rest"] == target - kept and pm.keyframes is None and pm.atoms is None
    pp = pm.planner
    assert len(pp.kf_emb) == 0 and len(pp.sup_pos) == 0 and pp.index.H == 1 and pp.atoms is None
    assert pp.config.fine and pp.config.refine_steps == 15 and pp.config.approach_m == 0.0
    assert variant_key(pv, run.base_cfg) != variant_key(Variant("x", "main", "implicit", planner=pv.planner),
                                                        run.base_cfg)
    rows, absent, figs = run.ask(gm, figures=True)
    assert len(rows) == len(run.present) * len(run.start_poses) and len(absent) == len(run.absent)
    assert len(figs) == len(run.figure_queries) and figs[0]["map"]
    assert all(r["found"] is None for r in rows)  # baselines carry no 'found'


def test_batched_rows_answer_as_single_queries(seed_run):
    """The paper's LAMP row (field search + Adam) is asked in batches: its answers are those of
    single queries (up to float32 rounding of a batch's products), and its rows say how far the
    fine stage moved the goal from the coarse viewing pose."""
    from lamp_core.bench.config import PAPER_LAMP
    from lamp_core.bench.run import answer_of, batched

    run = seed_run
    pv = next(v for v in default_variants(BENCH_PRESETS["tiny"]) if v.name == PAPER_LAMP)
    pm, _ = run.prepare(pv, {}, {}, normalise(pv, run.base_cfg)[2])
    nm, _ = run.prepare(Variant("n", "main", "node", baseline={"nodes": "dense"}), {}, {}, {})
    assert batched(pm) and not batched(nm)
    items = [(q, s, z, sp) for q, z in enumerate(run.z_present[:3]) for s, sp in enumerate(run.start_poses)]
    answers, ms, check = run._ask_batched(pm, items)
    for (_, _, z, sp), a in zip(items, answers):
        single = answer_of(pm.query(z, sp))
        np.testing.assert_allclose(a["goal"], single["goal"], atol=1e-3)
        assert a["score"] == pytest.approx(single["score"], abs=1e-4) and a["coarse_goal"] is not None
    assert check["timed"] == 3 and check["max_goal_diff_m"] < 1e-3
    assert [m is not None for m in ms] == [s == 0 for _, s, _, _ in items]  # start 0 timed
    rows, _, _ = run.ask(pm)
    assert all(r["coarse_dist"] >= 0 and r["fine_travel_m"] >= 0 for r in rows)
    assert sum(r["ms"] is not None for r in rows) == min(8, len(run.present))
