"""Running the paper benchmark: one simulated site per seed, cached builds, every variant
asked the same queries (present and absent targets), numbers collected per seed.

Per seed: simulate the site (cached), train the implicit map for each distinct build
override set (cached by the build configuration and the capture's hash), sample graphs
from the trained field for the node-selection study (field trained once), prepare the
baselines (memory-matched ones matched against that seed's implicit bundle) and ask every
variant every query. Torch's thread count is set on purpose (``lamp_core.threads``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..baselines import (DEFAULT_PRECISION, BaselineResult, GridConfig, GridMap, NodeMap, Router,
                         graph_file_nbytes, match_grid_cells, match_node_count, precision_dtype, ram_nbytes,
                         resident_nbytes)
from ..bundle import PART_ROLES, sha256_file
from ..errors import ConfigError
from ..evaluate import Scorer, truth_starts
from ..observations import read_observations
from .config import BENCH_PRESETS, BenchPreset, Variant, canonical, default_variants

log = logging.getLogger(__name__)
FORMAT = "lamp-bench-paper/1"
BUILD_SOURCES = ("build.py", "field.py", "train.py", "vmf.py", "graph.py", "sampling.py", "bundle.py")
"""Modules whose source is part of a cached build's key (a changed trainer rebuilds)."""
SIM_SOURCES = ("sim", "geometry.py")
"""The simulator's source (the ``sim`` package, every module of it, and the slab tests it uses):
part of a cached site's key."""


# --------------------------------------------------------------------------- configuration
def build_config(base, overrides: dict[str, Any]):
    """``base`` BuildConfig with BuildConfig or TrainConfig fields of ``overrides`` applied."""
    from ..build import BuildConfig
    from ..train import TrainConfig

    b = {k: v for k, v in overrides.items() if k in BuildConfig.__dataclass_fields__}
    t = {k: v for k, v in overrides.items() if k in TrainConfig.__dataclass_fields__ and k not in b}
    unknown = sorted(set(overrides) - set(b) - set(t))
    if unknown:
        raise ConfigError(f"unknown build override(s) {unknown}: use BuildConfig or TrainConfig fields",
                          pointer=unknown[0])
    return replace(base, train=replace(base.train, **t), **b) if t else replace(base, **b)


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def _drop_defaults(over: dict[str, Any], *bases: Any) -> dict[str, Any]:
    """``over`` without the entries equal to the base value (the first base having the field)."""
    out = {}
    for k, v in over.items():
        base = next((b for b in bases if hasattr(b, k)), None)
        if base is None or _plain(getattr(base, k)) != _plain(v):
            out[k] = v
    return out


def normalise(v: Variant, base_build) -> tuple[dict, dict, dict]:
    """``(build, sampling, planner)`` overrides of ``v`` that differ from the defaults."""
    from ..planner import PlannerConfig

    return (_drop_defaults(v.build, base_build, base_build.train),
            _drop_defaults(v.sampling, base_build.sampling),
            _drop_defaults(v.planner, PlannerConfig()))


def variant_key(v: Variant, base_build) -> str:
    b, s, p = normalise(v, base_build)
    return canonical({"kind": v.kind, "build": b, "sampling": s if v.kind != "grid" else {},
                      "planner": p, "baseline": v.baseline, **({"without": sorted(v.without)} if v.without else {})})


# --------------------------------------------------------------------------- caching
def _code_fingerprint(*modules: str) -> str:
    here = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for m in modules:
        p = here / m
        for f in (sorted(p.glob("*.py")) if p.is_dir() else [p]):
            h.update(f.read_bytes())
    return h.hexdigest()[:10]


def cached_site(cache: Path, sim_preset: str, seed: int, vocabulary: str = "tuning") -> Path:
    """The simulated capture of ``(sim_preset, seed)`` (with truth.json) in the query phrasings of
    ``vocabulary``, simulated once per version of the simulator's source."""
    from ..sim import write_sim

    voc = "" if vocabulary == "tuning" else f"-{vocabulary}"
    d = cache / f"{sim_preset}-seed{seed}{voc}-sim{_code_fingerprint(*SIM_SOURCES)}" / "capture"
    if not (d / "truth.json").is_file():
        write_sim(d, preset=sim_preset, seed=seed, cfg_overrides={"vocabulary": vocabulary} if voc else None,
                  observations=sim_preset != "building")  # the per-object grid's input
    return d


def cached_bundle(cache: Path, capture, cap_dir: Path, cfg, progress: bool) -> tuple[Path, float | None]:
    """The bundle of ``cfg`` on ``capture``, built once per (configuration, capture content,
    version of the build's source). Returns ``(path, build seconds or None when cached)``."""
    from ..build import build_map

    code = _code_fingerprint(*BUILD_SOURCES)
    key = hashlib.sha256((canonical(cfg.to_dict()) + sha256_file(cap_dir / "embeddings.npy") + code).encode()).hexdigest()[:16]
    out = cap_dir.parent / f"bundle-{key}"
    if (out / "bundle.json").is_file():
        return out, None
    t = time.perf_counter()
    build_map(capture, cfg, out, progress=progress)
    return out, time.perf_counter() - t


ANSWERING_ROLES = ("field", "graph", "traversal", "keyframes", "atoms")
"""Bundle part roles (``lamp_core.bundle.PART_ROLES``) that answer a query."""


def implicit_bytes(lamp_map, graph_bytes: int | None = None, without: tuple[str, ...] = ()) -> int:
    """Bytes at rest of what the implicit map answers with: the bundle's parts of the roles in
    :data:`ANSWERING_ROLES` (field, graph, traversal: the fine stage's visited positions, the
    keyframe memory, the site atoms) and bundle.json (normalisation, rig); no evaluation or display files.
    ``graph_bytes`` replaces the bundle graph's (a re-sampled graph); ``without``: roles left out
    (a row that answers without the keyframe memory or the site atoms)."""
    sizes = lamp_map.meta.get("sizes") or {}
    roles = tuple(r for r in ANSWERING_ROLES if r not in without)
    b = sum(int(n) for f, n in sizes.items() if PART_ROLES.get(f) in roles and f != "graph.npz")
    b += int(sizes.get("graph.npz", 0)) if graph_bytes is None else int(graph_bytes)
    if lamp_map.path is not None and (Path(lamp_map.path) / "bundle.json").is_file():
        b += (Path(lamp_map.path) / "bundle.json").stat().st_size
    return b


def reweighted(scores: dict[str, np.ndarray], weights) -> dict[str, np.ndarray]:
    """``scores`` (``compute_scores`` output) with ``total`` recombined for ``weights``
    (w_vc, w_u, w_ss): the LAMP score's ablations without scoring the graph again."""
    w = np.asarray(weights, dtype=np.float64)
    total = (w[0] * scores["view_coverage"] + w[1] * scores["uncertainty"] + w[2] * scores["sensitivity"]) / w.sum()
    return {**scores, "total": total}


# --------------------------------------------------------------------------- one seed
class SeedRun:
    """Everything of one seed: site, builds, sampled graphs, queries."""

    def __init__(self, preset: BenchPreset, seed: int, cache: Path, progress: bool):
        from ..build import BuildConfig
        from ..capture import read_capture
        from ..encoders import get_encoder
        from ..graph import build_graph

        self.preset, self.seed, self.cache, self.progress = preset, seed, cache, progress
        self.timing: dict[str, float] = {}
        t = time.perf_counter()
        self.cap_dir = cached_site(cache, preset.sim_preset, seed, preset.vocabulary)
        self.capture = read_capture(self.cap_dir)
        self.truth = json.loads((self.cap_dir / "truth.json").read_text())
        self.timing["site_s"] = time.perf_counter() - t
        self.base_cfg = BuildConfig.preset(preset.build_preset)
        full = build_graph(self.capture.poses, self.capture.steps, self.base_cfg.graph)
        self.full = full if full.is_connected() else full.largest_component()
        self.emb = np.asarray(self.capture.embeddings, dtype=np.float32)  # [N, d]
        self.dim = int(self.emb.shape[1])
        self.starts, self.start_poses = truth_starts(self.truth, preset.starts)
        self.scorer = Scorer(self.truth, self.starts)
        enc = get_encoder(self.capture.encoder)
        t = time.perf_counter()
        self.present = [(obj, q) for obj in self.truth["objects"] for q in obj["queries"][: preset.queries_per_object]]
        self.absent = [(a, q) for a in self.truth.get("absent_queries", []) for q in a["queries"]]
        texts = [q for _, q in self.present] + [q for _, q in self.absent]
        z = np.asarray(enc.embed_text(texts), dtype=np.float32)
        self.timing["text_embed_ms_per_query"] = (time.perf_counter() - t) * 1e3 / max(1, len(texts))
        self.z_present, self.z_absent = z[: len(self.present)], z[len(self.present):]
        self._maps: dict[str, Any] = {}
        self._scores: dict[str, dict[str, np.ndarray]] = {}
        self._graphs: dict[tuple[str, str], Any] = {}
        self.builds: dict[str, dict[str, Any]] = {}
        self.batch_check: dict[str, Any] | None = None

    # -- builds ------------------------------------------------------------------------
    def lamp_map(self, build: dict[str, Any]):
        from ..bundle import load_bundle

        key = canonical(build)
        if key not in self._maps:
            cfg = build_config(self.base_cfg, build)
            path, secs = cached_bundle(self.cache, self.capture, self.cap_dir, cfg, self.progress)
            self._maps[key] = load_bundle(path)
            self.builds[key] = {"build": build, "bundle": str(path), "build_s": secs,
                                "cached": secs is None}
        return self._maps[key]

    def graph(self, build: dict[str, Any], sampling: dict[str, Any], n_nodes: int | None = None):
        """The sampled graph of ``sampling`` overrides (and ``n_nodes``) on the field of ``build``."""
        from ..sampling import compute_scores, sample_graph

        m = self.lamp_map(build)
        if not sampling and n_nodes is None:
            return m.graph
        over = {**sampling, **({"n_nodes": n_nodes} if n_nodes is not None else {})}
        key = (canonical(build), canonical(over))
        if key not in self._graphs:
            if "weights" in over:
                over["weights"] = tuple(over["weights"])
            cfg = replace(self.base_cfg.sampling, **over)
            bk = canonical(build)
            if bk not in self._scores:
                self._scores[bk] = compute_scores(self.full, m.field, self.base_cfg.sampling)
            s = self._scores[bk]
            self._graphs[key] = sample_graph(self.full, None, cfg, scores=reweighted(s, cfg.weights))
            if len(self._graphs) > 64:
                self._graphs.pop(next(iter(self._graphs)))
        return self._graphs[key]

    # -- methods -----------------------------------------------------------------------
    def prepare(self, v: Variant, build: dict, sampling: dict, planner: dict) -> tuple[Any, dict[str, Any]]:
        """The map that answers for ``v`` and its facts (bytes at rest, sizes)."""
        from ..geometry import yaw_from_camera_quat
        from ..lampmap import LampMap
        from ..planner import PlannerConfig

        m = self.lamp_map(build)
        info: dict[str, Any] = {}
        if v.kind == "implicit":
            g = self.graph(build, sampling)
            wo = tuple(v.without)
            lm = LampMap(m.meta, m.field, g, traversal=m.traversal, path=m.path,
                         keyframes=None if "keyframes" in wo else m.keyframes, atoms=None if "atoms" in wo else m.atoms,
                         planner_config=PlannerConfig().replace(**planner))
            _ = lm.planner  # the coarse-stage caches, outside the query timings
            info.update(bytes_at_rest=implicit_bytes(m, None if g is m.graph else graph_file_nbytes(g), wo),
                        nodes=g.num_nodes)
            return lm, info
        prec = v.baseline.get("precision", DEFAULT_PRECISION)  # the baselines' storage precision
        if v.kind == "node":
            mode = v.baseline.get("nodes", "count")
            ap = v.baseline.get("approach_m")  # None: the implicit map's default approach step
            kw = {"approach_m": ap, "precision": prec}
            if mode == "count":
                g = self.graph(build, sampling)
                nm = NodeMap(g.poses, self.emb[g.source_index], Router(g), rows_are_nodes=True, **kw)
            elif mode == "memory":
                target = implicit_bytes(m)
                samp = {**sampling, "method": v.baseline.get("select", "lamp")}
                per = self.dim * np.dtype(precision_dtype(prec)).itemsize

                def bytes_of(k: int) -> int:
                    return graph_file_nbytes(self.graph(build, samp, k)) + k * per

                k, got = match_node_count(bytes_of, target, self.full.num_nodes)
                g = self.graph(build, samp, k)
                nm = NodeMap(g.poses, self.emb[g.source_index], Router(g), rows_are_nodes=True, **kw)
                info.update(target_bytes=target, matched_bytes=got)
            elif mode == "fraction":
                k = max(1, int(round(float(v.baseline.get("fraction", 0.5)) * self.full.num_nodes)))
                g = self.graph(build, {**sampling, "method": v.baseline.get("select", "random_node")}, k)
                nm = NodeMap(g.poses, self.emb[g.source_index], Router(g), rows_are_nodes=True, **kw)
            elif mode == "dense":
                nm = NodeMap(self.capture.poses, self.emb, Router(m.graph), **kw)
            else:
                raise ConfigError(f"node baseline 'nodes' must be count, memory, fraction or dense, got {mode!r}",
                                  pointer="baseline.nodes")
            info.update(bytes_at_rest=nm.bytes_at_rest(), nodes=len(nm.poses), precision=prec)
            return nm, info
        # grid
        truth = self.truth
        boxes = np.array([[*o["min"][:2], *o["max"][:2]] for o in truth["obstacles"]], dtype=np.float64).reshape(-1, 4)
        lo, hi = np.asarray(truth["bounds"]["min"], float), np.asarray(truth["bounds"]["max"], float)
        hfov = float((self.capture.meta.get("sim_config") or {}).get("hfov_deg", 90.0))
        opts = {k: val for k, val in v.baseline.items() if k not in ("cell_m", "precision", "observe")}
        cell = v.baseline.get("cell_m", self.preset.grid_dense_cell_m)
        gcfg = GridConfig(**{"range_m": self.preset.grid_range_m, "hfov_deg": hfov, **opts,
                             "cell_m": self.preset.grid_dense_cell_m if cell == "memory" else float(cell)})
        pos, yaw = self.capture.poses[:, :3], yaw_from_camera_quat(self.capture.poses[:, 3:])
        router = Router(m.graph)
        gb = graph_file_nbytes(m.graph)
        max_cells = None
        if cell == "memory":
            target = implicit_bytes(m)
            gcfg = replace(gcfg, cell_m=max(gcfg.cell_m, 1.0))
            gcfg, max_cells = match_grid_cells(pos, yaw, lo, hi, gcfg, target, gb, self.dim, boxes, precision=prec)
            info["target_bytes"] = target
        observe = v.baseline.get("observe", "image")
        if observe == "objects":  # the grid that localises: per-object observations splatted at their ranges
            obs = read_observations(self.cap_dir)
            if obs is None:
                raise ConfigError(f"{self.cap_dir}: no observations.npz (the per-object grid's input); "
                                  f"simulate the site again (lamp sim --object-observations)", pointer="baseline.observe")
            gm = GridMap.build_observed(pos, yaw, obs, lo, hi, router, gcfg, boxes, max_cells=max_cells,
                                        progress=self.progress, precision=prec)
        elif observe == "image":
            gm = GridMap.build(pos, yaw, self.emb, lo, hi, router, gcfg, boxes, max_cells=max_cells,
                               progress=self.progress, precision=prec)
        else:
            raise ConfigError(f"grid baseline 'observe' must be image or objects, got {observe!r}",
                              pointer="baseline.observe")
        gm._graph_bytes = gb
        info.update(bytes_at_rest=gm.bytes_at_rest(), cell_m=gcfg.cell_m, cells=gm.n_cells, precision=prec)
        return gm, info

    # -- queries -----------------------------------------------------------------------
    @property
    def figure_queries(self) -> list[int]:
        """Present queries drawn in the top-down figures: the first phrasing of the first objects."""
        q = self.preset.queries_per_object
        return [j * q for j in range(self.preset.figures) if j * q < len(self.present)]

    def ask(self, method, figures: bool = False) -> tuple[list[dict], list[dict], list[dict]]:
        """Every present query from every start, every absent one from ``absent_starts``.
        Returns ``(present rows, absent rows, figure paths)``.

        An implicit map whose fine stage runs the field search (:func:`batched`) is asked in
        batches (``Planner.query_batch``: one field pass and one Adam pass over the candidates of
        :data:`BATCH` queries; the answers are those of single queries); its per-query times are
        then those of :data:`TIMED` single queries (the first start of the first queries), each
        checked against its batched answer (``batch_check`` in the variant's facts)."""
        fig_q = set(self.figure_queries) if figures else set()
        pairs = [(qi, si, z, sp) for qi, z in enumerate(self.z_present) for si, sp in enumerate(self.start_poses)]
        apairs = [(ai, si, z, sp) for ai, z in enumerate(self.z_absent)
                  for si, sp in enumerate(self.start_poses[: self.preset.absent_starts])]
        if batched(method):
            answers, ams, self.batch_check = self._ask_batched(method, pairs + apairs)
        else:
            answers, ams, self.batch_check = [], [], None
            for _, _, z, sp in pairs + apairs:
                t = time.perf_counter()
                answers.append(answer_of(method.query(z, sp)))
                ams.append((time.perf_counter() - t) * 1e3)
        rows, absent, figs = [], [], []
        for (qi, si, _, _), a, ms in zip(pairs, answers, ams):
            obj, text = self.present[qi]
            row = self.scorer.score(obj, si, a["goal"][:2], a["length"])
            row.update(query=qi, score=a["score"], found=a["found"], confidence=a["confidence"], ms=ms)
            if a.get("coarse_goal") is not None:  # the fine stage's input: did it move the goal closer?
                c = np.asarray(obj["center"], dtype=np.float64)[:2]
                row.update(coarse_dist=float(np.linalg.norm(a["coarse_goal"][:2] - c)),
                           fine_travel_m=float(np.linalg.norm(a["coarse_goal"][:2] - a["goal"][:2])))
            rows.append(row)
            if qi in fig_q and si == 0:
                figs.append({"query": qi, "text": text, "object": obj["id"], "goal": a["goal"][:2].tolist(),
                             "path": np.asarray(a["path"])[:, :2].round(2).tolist(), "success": row["success"],
                             "map": map_points(method, self.z_present[qi])})
        for (ai, si, _, _), a, ms in zip(apairs, answers[len(pairs):], ams[len(pairs):]):
            absent.append({"absent": ai, "start": si, "score": a["score"],
                           "found": a["found"], "confidence": a["confidence"], "ms": ms})
        return rows, absent, figs

    def _ask_batched(self, method, items: list[tuple]) -> tuple[list[dict], list[float | None], dict[str, Any]]:
        """Answers of ``items`` (``(query, start, z, start pose)``) in batches of :data:`BATCH`;
        times of the first :data:`TIMED` items from start 0, asked one by one, and the largest
        distance between such a single answer's goal and its batched one."""
        answers: list[dict] = []
        for i in range(0, len(items), BATCH):
            chunk = items[i: i + BATCH]
            for res in method.query_batch([(z, sp, {}) for _, _, z, sp in chunk]):
                if isinstance(res, BaseException):
                    raise res
                answers.append(answer_of(res))
        ms: list[float | None] = [None] * len(items)
        diffs = []
        for i in [i for i, it in enumerate(items) if it[1] == 0][:TIMED]:
            t = time.perf_counter()
            a = answer_of(method.query(items[i][2], items[i][3]))
            ms[i] = (time.perf_counter() - t) * 1e3
            diffs.append(float(np.linalg.norm(a["goal"] - answers[i]["goal"])))
        return answers, ms, {"timed": len(diffs), "batch": BATCH,
                             "max_goal_diff_m": max(diffs) if diffs else None,
                             "differing": int(sum(d > 1e-6 for d in diffs))}


BATCH = 64
"""Queries per ``query_batch`` call of a batched implicit row (:meth:`SeedRun.ask`)."""
TIMED = 8
"""Single queries timed (and checked against their batched answers) per batched row and seed."""


def batched(method) -> bool:
    """Whether :meth:`SeedRun.ask` asks ``method`` in batches: an implicit map whose fine stage
    runs the field search (the sampled candidates and the Adam steps dominate its time)."""
    cfg = getattr(method, "planner_config", None)
    return bool(getattr(cfg, "fine", False)) and hasattr(method, "query_batch")


def map_points(method, z: np.ndarray, most: int = 3000) -> list[list[float]]:
    """``[[x, y, cosine], ...]`` of what a map stores, scored against goal ``z`` (the implicit
    map: its nodes at their best coarse heading; node maps: their poses; grids: their cells),
    at most ``most`` of them (a seeded random subset, the best 10% always kept) for the figures."""
    zn = np.asarray(z, dtype=np.float32) / max(float(np.linalg.norm(z)), 1e-12)
    if isinstance(method, GridMap):
        xy, s = method.centres, method.emb @ zn
    elif isinstance(method, NodeMap):
        xy, s = method.poses[:, :2], method.emb @ zn
    else:
        xy, s = method.graph.poses[:, :2], method.node_similarities(zn)
    idx = np.arange(len(s))
    if len(idx) > most:
        top = np.argsort(-s)[: most // 10]
        rest = np.random.default_rng(0).choice(np.setdiff1d(idx, top), most - len(top), replace=False)
        idx = np.sort(np.concatenate([top, rest]))
    return np.concatenate([np.asarray(xy, dtype=np.float64)[idx].round(2), np.round(s[idx, None], 3)], 1).tolist()


def answer_of(res) -> dict[str, Any]:
    """Goal position, path length, best score and (where the result has them) ``found`` and
    ``confidence`` of a planner :class:`~lamp_core.planner.QueryResult` or a
    :class:`~lamp_core.baselines.BaselineResult`."""
    if isinstance(res, BaselineResult):
        path = res.path if res.path is not None else res.goal_pose[None, :3]
    else:
        path = np.concatenate([res.coarse_waypoints, res.fine_poses[:, :3]], 0)
    found = getattr(res, "found", None)
    conf = getattr(res, "confidence", None)
    cands = getattr(res, "candidates", None)
    return {"goal": np.asarray(res.goal_pose, dtype=np.float64)[:3], "length": float(res.length_m),
            "score": float(res.goal_score), "path": path,
            "found": None if found is None else bool(found), "confidence": None if conf is None else float(conf),
            # the coarse stage's viewing pose (the fine stage's input; implicit maps)
            "coarse_goal": np.asarray(cands[0].pose, dtype=np.float64)[:3] if cands else None}


def machine_info(threads: int | None) -> dict[str, Any]:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return {"cpu": cpu, "cores": cores, "machine": platform.machine(), "python": platform.python_version(),
            "torch": torch.__version__, "torch_threads": threads if threads is not None else torch.get_num_threads(),
            "gpu": None}


def source_info() -> dict[str, Any]:
    """The git commit of the code that ran (and whether lamp_core/ differed from it), or nulls
    outside a git checkout."""
    import subprocess

    here = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--", "."], capture_output=True,
                               text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": sha, "dirty": bool(dirty)}


def set_bench_threads(threads: int | None) -> int:
    """Torch intra-op threads for the benchmark (``lamp_core.threads`` role ``bench``)."""
    import torch

    try:
        from ..threads import set_threads
    except ImportError:  # pragma: no cover - older tree
        torch.set_num_threads(threads or 1)
        return torch.get_num_threads()
    return set_threads("bench", threads).threads


def run_bench(preset: str | BenchPreset, seeds: list[int], *, cache: str | Path, variants: list[Variant] | None = None,
              progress: bool = True, threads: int | None = None,
              on_variant: Callable[[int, Variant, dict], None] | None = None) -> dict[str, Any]:
    """Run every variant on every seed's site; returns the JSON-able results document that
    :func:`lamp_core.bench.report.write_report` turns into the report."""
    from tqdm.auto import tqdm

    if isinstance(preset, str):
        if preset not in BENCH_PRESETS:
            raise ConfigError(f"unknown bench preset {preset!r}; choose from {sorted(BENCH_PRESETS)}", pointer="preset")
        name, preset = preset, BENCH_PRESETS[preset]
    else:
        name = preset.sim_preset
    if not seeds:
        raise ConfigError("give at least one seed", pointer="seeds")
    n_threads = set_bench_threads(threads)
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    variants = variants if variants is not None else default_variants(preset)
    t_all = time.perf_counter()
    from ..build import BuildConfig

    base_build = BuildConfig.preset(preset.build_preset)
    keys = [variant_key(v, base_build) for v in variants]
    order = sorted(dict.fromkeys(keys), key=lambda k: (json.loads(k)["build"] != {}, k))  # base build first
    results: dict[str, dict[str, Any]] = {k: {"per_seed": {}} for k in order}
    figures: dict[str, Any] = {}
    seeds_info: dict[str, Any] = {}
    fig_keys = {variant_key(v, base_build) for v in variants if v.group == "main"}
    for si, seed in enumerate(tqdm(seeds, desc="seeds", disable=not progress)):
        t_seed = time.perf_counter()
        run = SeedRun(preset, int(seed), cache, progress)
        todo = [k for k in order if preset.retrain_seeds is None or si < preset.retrain_seeds
                or not json.loads(k)["build"]]
        stage = tqdm(todo, desc=f"seed {seed}: variants", disable=not progress, leave=False)
        for key in stage:
            v = variants[keys.index(key)]
            stage.set_postfix_str(f"{v.kind}: {v.name}"[:48])
            build, sampling, planner = normalise(v, base_build)
            t = time.perf_counter()
            method, info = run.prepare(v, build, sampling, planner)
            info["prepare_s"] = time.perf_counter() - t
            t = time.perf_counter()
            rows, absent, figs = run.ask(method, key in fig_keys and key not in figures)
            info["queries_s"] = time.perf_counter() - t
            if run.batch_check is not None:
                info["batch_check"] = run.batch_check
            info["resident_bytes"] = int(resident_nbytes(method.planner) if v.kind == "implicit"
                                         else method.resident_nbytes())
            # Everything the loaded map holds in RAM to answer: for the implicit map the planner's
            # float32 caches of the field (node headings, edge support points), the keyframe memory,
            # the field's weights and the graph; for the baselines their vectors, poses, graph, caches.
            info["ram_bytes"] = int(ram_nbytes(method.planner) if v.kind == "implicit" else method.ram_nbytes())
            results[key]["per_seed"][str(seed)] = {**info, "rows": rows, "absent": absent}
            if figs:
                figures[key] = {"seed": seed, "paths": figs}
            if on_variant:
                on_variant(seed, v, info)
            del method
        run.timing["total_s"] = time.perf_counter() - t_seed
        seeds_info[str(seed)] = {"timing": run.timing, "builds": list(run.builds.values()),
                                 "capture_poses": len(run.capture), "full_graph_nodes": run.full.num_nodes,
                                 "present_queries": len(run.present) * len(run.start_poses),
                                 "queries": [{"object": o["id"], "text": q} for o, q in run.present],
                                 "absent": [{"name": a["name"], "text": q} for a, q in run.absent],
                                 "absent_queries": len(run.absent) * min(preset.absent_starts, len(run.start_poses))}
        if str(seeds[0]) == str(seed):
            figures["_site"] = site_figure_context(run)
    return {"format": FORMAT, "preset": name, "bench_preset": preset.to_dict(), "seeds": [int(s) for s in seeds],
            "machine": machine_info(n_threads), "source": source_info(), "variants": [{**v.to_dict(), "key": k} for v, k in zip(variants, keys)],
            "results": results, "seed_info": seeds_info, "figures": figures,
            "success_radius_m": float(run.truth["success_radius_m"]), "wall_s": time.perf_counter() - t_all,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def site_figure_context(run: SeedRun) -> dict[str, Any]:
    """What the top-down figures draw under the routes: buildings, the traversal, the objects
    asked about, the start."""
    m = run.lamp_map({})
    qs = run.figure_queries
    objs = [run.present[q][0] for q in qs]
    trav = m.traversal if m.traversal is not None else m.graph.poses[:, :3]
    return {"seed": run.seed, "obstacles": [[*o["min"][:2], *o["max"][:2]] for o in run.truth["obstacles"]],
            "traversal": np.asarray(trav)[:, :2].round(2).tolist(),
            "nodes": m.graph.poses[:, :2].round(2).tolist(),
            "objects": [{"id": o["id"], "name": o["name"], "center": o["center"][:2]} for o in objs],
            "texts": [run.present[q][1] for q in qs],
            "start": run.starts[0][:2].tolist(), "bounds": run.truth["bounds"]}
