"""The ``lamp`` command line: sim, build, query, eval, import (+ commands from plugins).

Other packages add sub-commands through the entry-point group ``lamp.commands``: each
entry is a function ``add(subparsers)`` that registers a parser whose ``func`` handles it
(the service's ``lamp serve`` comes this way, so the core never imports the service).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from importlib.metadata import entry_points
from pathlib import Path

from . import presets
from .errors import LampError


def _start_arg(v, where: str = "--start") -> dict | None:
    """A start as ``lamp_core.query.parse_start`` takes it, from ``x,y,z[,yaw]`` text, a
    ``[x, y, z, yaw]`` list, or a JSON object (any start form, e.g. a PoseStamped)."""
    if v is None or isinstance(v, dict):
        return v
    if isinstance(v, str) and v.lstrip().startswith("{"):
        try:
            return json.loads(v)
        except json.JSONDecodeError as e:
            raise LampError(f"{where}: not valid JSON ({e})", code="BAD_POSE") from None
    vals = v.split(",") if isinstance(v, str) else v
    if not isinstance(vals, list) or len(vals) not in (3, 4):
        raise LampError(f"{where} {v!r}: expected x,y,z[,yaw] numbers or a JSON start object", code="BAD_POSE")
    try:
        nums = [float(x) for x in vals]
    except (TypeError, ValueError):
        raise LampError(f"{where} {v!r}: expected x,y,z[,yaw] numbers", code="BAD_POSE") from None
    return {"position": dict(zip("xyz", nums[:3])), "yaw": nums[3] if len(nums) == 4 else 0.0}


def cmd_sim(args) -> int:
    from .sim import write_sim

    over = {"vocabulary": args.vocabulary} if args.vocabulary != "tuning" else None
    if args.scenario:
        from .sim.scenario import write_scenario

        out = write_scenario(args.out, preset=args.preset, seed=args.seed, kind=args.scenario, cfg_overrides=over)
        print(json.dumps({k: str(Path(out) / k) for k in ("original", "update", "scenario.json")}))
        return 0
    kw = {"observations": True} if args.object_observations else {}
    out = write_sim(args.out, preset=args.preset, seed=args.seed, cfg_overrides=over, **kw)
    site = Path(out) / "site.yaml"  # a multi-level preset: one capture per level + the site file
    print(json.dumps({"capture": str(out), "truth": str(Path(out) / "truth.json"),
                      **({"site": str(site)} if site.is_file() else {})}))
    return 0


def cmd_build(args) -> int:
    from dataclasses import replace

    from .build import BuildConfig, build_map
    from .capture import read_capture
    from .sampling import SamplingConfig
    from .site import build_site, find_site_file

    if not (Path(args.capture) / "capture.json").is_file() and find_site_file(args.capture):
        site, reports = build_site(args.capture, args.out, preset=args.preset, progress=not args.quiet,
                                   device=args.device, with_baseline=args.with_baseline)
        print(json.dumps({"site": str(site), "levels": {lv: {"graph": r["graph"], "timing": r["timing"]}
                                                         for lv, r in reports.items()}}, default=float))
        return 0
    cap = read_capture(args.capture)
    preset = args.preset or cap.meta.get("preset") or "default"
    cfg = BuildConfig.preset(preset)
    if args.nodes is not None or args.sampling is not None:
        s = cfg.sampling
        cfg = replace(cfg, sampling=SamplingConfig(**{**s.__dict__,
                                                      **({"n_nodes": args.nodes} if args.nodes else {}),
                                                      **({"method": args.sampling} if args.sampling else {})}))
    if getattr(args, "components", None) is not None:  # a vMF mixture field (lamp_core.mixture)
        cfg = replace(cfg, field_overrides={**cfg.field_overrides, "components": args.components})
    if getattr(args, "found_vocabulary", False):
        cfg = replace(cfg, found_vocabulary=True)
    out, report = build_map(cap, cfg, args.out, progress=not args.quiet, device=args.device,
                            with_baseline=args.with_baseline)
    choice = getattr(args, "thread_choice", None)
    print(json.dumps({"bundle": str(out), "preset": preset, "graph": report["graph"],
                      "training": report["training"], "timing": report["timing"], "parts": report["parts"],
                      "torch_threads": choice.to_dict() if choice else None}, default=float))
    return 0


def cmd_update(args) -> int:
    from dataclasses import replace

    from .capture import read_capture
    from .update import UpdateConfig, update_map

    cfg = UpdateConfig()
    if args.epochs is not None:
        cfg = replace(cfg, epochs=args.epochs)
    out, report = update_map(args.bundle, read_capture(args.capture), args.out, cfg, device=args.device)
    print(json.dumps({"bundle": str(out), "lineage": report["lineage"], "merge": report["merge"],
                      "replay": report["replay"], "train": report["train"], "timing": report["timing"]},
                     default=float))
    return 0


def cmd_query(args) -> int:
    from .bundle import load_bundle
    from .query import default_start, run_query
    from .site import Site, find_site_file, load_site  # per command, as every command here: `lamp --help` stays light

    site_file = None if (Path(args.bundle) / "bundle.json").is_file() else find_site_file(args.bundle)
    # A site file's every level, or the bundle as a one-level site: one runner either way.
    site = load_site(site_file, device=args.device) if site_file else Site.single(load_bundle(args.bundle))
    m = site.maps[site.check_level(args.level or site.levels[0])]
    try:
        options = json.loads(args.options) if args.options else {}
    except json.JSONDecodeError as e:
        raise LampError(f"--options: not valid JSON ({e})", code="BAD_OPTIONS") from None
    if not isinstance(options, dict):
        raise LampError("--options must be a JSON object", code="BAD_OPTIONS")
    options.setdefault("top_k", args.top_k)
    if args.no_fine:
        options["fine"] = False

    def one(goal: dict, start: dict | None, opts: dict) -> dict:
        start = start if start is not None else default_start(m)
        if "level_name" not in start:
            start = {**start, "level_name": m.level}
        return run_query(site, {"goal": goal, "start": start, "options": opts}, device=args.device)

    if args.batch:
        for ln, line in enumerate(Path(args.batch).read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                item = json.loads(line)
                if not isinstance(item, dict):
                    raise LampError("each line must be a JSON object", code="BAD_REQUEST")
                goal = {k: item[k] for k in ("text", "embedding") if k in item}
                if "image" in item:
                    goal["image"] = Path(item["image"]).read_bytes()
                out = one(goal, _start_arg(item.get("start"), "start"), {**options, **(item.get("options") or {})})
            except json.JSONDecodeError as e:
                out = {"error": {"code": "BAD_REQUEST", "detail": f"{args.batch} line {ln}: {e}"}}
            except LampError as e:
                out = {"error": {"code": e.code, "detail": f"{args.batch} line {ln}: {e}"}}
            except OSError as e:
                out = {"error": {"code": "BAD_GOAL", "detail": f"{args.batch} line {ln}: {e}"}}
            print(json.dumps(out))
        return 0
    if args.text is None and args.image is None:
        raise LampError("give --text, --image or --batch", code="BAD_GOAL")
    try:
        goal = {"text": args.text} if args.image is None else {"image": Path(args.image).read_bytes()}
    except OSError as e:
        raise LampError(f"--image: {e}", code="BAD_GOAL") from None
    print(json.dumps(one(goal, _start_arg(args.start), options), indent=None if args.compact else 2))
    return 0


def cmd_eval(args) -> int:
    from .bundle import load_bundle
    from .evaluate import EvalConfig, evaluate, format_table
    from .site import find_site_file

    if not (Path(args.bundle) / "bundle.json").is_file() and find_site_file(args.bundle):
        return _eval_site(args)
    m = load_bundle(args.bundle)
    truth = json.loads(Path(args.truth).read_text())
    cfg = EvalConfig(queries_per_object=args.queries_per_object, starts=args.starts)
    rep = evaluate(m, truth, cfg)
    if args.json:
        print(json.dumps(rep, indent=2, default=float))
    else:
        print(format_table(rep))
    return 0


def _eval_site(args) -> int:
    """``lamp eval`` on a site of several levels: cross-level success (lamp_core.evaluate_site)."""
    from .evaluate_site import SiteEvalConfig, evaluate_site, format_site_table
    from .sim import read_site_truth
    from .site import load_site

    site = load_site(args.bundle)
    site_truth, level_truths = read_site_truth(args.truth)
    rep = evaluate_site(site, site_truth, level_truths,
                        SiteEvalConfig(queries_per_object=args.queries_per_object, starts_per_level=args.starts))
    print(json.dumps(rep, indent=2, default=float) if args.json else format_site_table(rep))
    return 0


def _threads_arg(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument("--threads", type=int, default=None,
                        help=f"torch intra-op threads (overrides LAMP_TORCH_THREADS; default: {default}; "
                             f"0: torch's own)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lamp", description="LAMP: implicit language maps for robot navigation")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress at INFO level")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="simulate a site (simulated semantic camera) as a lamp-capture/1 directory")
    s.add_argument("--preset", default="tiny", choices=presets.names("sim"), help=presets.describe("sim"))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--vocabulary", default="tuning", choices=("tuning", "heldout"),
                   help="query phrasings of the truth: the catalogue's (tuning) or the held-out set "
                        "(other words for the same categories, plus new categories placed too)")
    s.add_argument("--scenario", choices=("extend", "change"), default=None,
                   help="an update scenario: the original capture and a second drive (a new area, or a "
                        "revisit after objects moved, went or came) in OUT/original and OUT/update, "
                        "each with its truth (lamp_core.sim.scenario)")
    s.add_argument("--object-observations", action="store_true",
                   help="also write observations.npz: each visible object's embedding at its bearing and range "
                        "(optional; the build ignores it, the per-object grid baseline splats it)")
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_sim)

    b = sub.add_parser("build", help="build a map bundle from a capture")
    b.add_argument("capture")
    b.add_argument("--out", required=True)
    b.add_argument("--preset", default=None,
                   help=f"{presets.describe('build')} (default: the capture's sim preset)")
    b.add_argument("--nodes", type=int, default=None, help="number of graph nodes kept by sampling")
    b.add_argument("--sampling", default=None,
                   help="lamp|random_node|random_degree|random_walk|forest_fire")
    b.add_argument("--device", default="cpu")
    b.add_argument("--components", type=int, default=None,
                   help="vMF mixture components of the field (default: the preset's, 1)")
    b.add_argument("--found-vocabulary", action="store_true",
                   help="calibrate 'not on this map' for this site from the shipped generic vocabulary")
    b.add_argument("--quiet", action="store_true", help="no progress bars")
    b.add_argument("--with-baseline", action="store_true",
                   help="also store the explicit baseline's node embeddings (explicit.npy, an evaluation "
                        "part the service never loads); needed by 'lamp eval' for its explicit row")
    b.add_argument("--clip-checkpoint", help="local open_clip weights (sets LAMP_CLIP_CHECKPOINT)")
    _threads_arg(b, "the cores available")
    b.set_defaults(func=cmd_build)

    u = sub.add_parser("update", help="update a map bundle with a new drive (no old capture needed); "
                                      "writes the next bundle")
    u.add_argument("bundle", help="the current map bundle")
    u.add_argument("capture", help="the new drive (lamp-capture/1, same site, level, frame and encoder)")
    u.add_argument("--out", required=True, help="where the updated bundle is written (atomically)")
    u.add_argument("--epochs", type=int, default=None, help="passes over the new drive (default 20)")
    u.add_argument("--device", default="cpu")
    _threads_arg(u, "the cores available")
    u.set_defaults(func=cmd_update)

    q = sub.add_parser("query", help="answer a language goal on a bundle; prints the JSON POST /v1/query answers")
    q.add_argument("bundle")
    q.add_argument("--text")
    q.add_argument("--image", help="an image file as the goal (maps with an image encoder)")
    q.add_argument("--start", help="x,y,z[,yaw] in the map frame, or a JSON start as POST /v1/query takes it "
                                   "(e.g. a PoseStamped); default: the first graph node")
    q.add_argument("--level", help="level of --start on a site of several levels (BUNDLE a site file or "
                                   "directory holding site.yaml: the goal is searched on every level)")
    q.add_argument("--top-k", type=int, default=5)
    q.add_argument("--options", help="JSON object of query options, as in POST /v1/query "
                                     "(e.g. '{\"nav_path_spacing_m\": 1.0}')")
    q.add_argument("--batch", help="JSONL file, one {\"text\": ..., \"start\": [x,y,z,yaw]} a line")
    q.add_argument("--no-fine", action="store_true", help="skip the fine stage")
    q.add_argument("--compact", action="store_true", help="one-line JSON")
    q.add_argument("--device", default="cpu")
    q.add_argument("--clip-checkpoint", help="local open_clip weights (sets LAMP_CLIP_CHECKPOINT)")
    _threads_arg(q, "min(cores, 2)")
    q.set_defaults(func=cmd_query)

    e = sub.add_parser("eval", help="success rate, SPL and GDist against simulator ground truth")
    e.add_argument("bundle")
    e.add_argument("--truth", required=True)
    e.add_argument("--json", action="store_true")
    e.add_argument("--queries-per-object", type=int, default=2)
    e.add_argument("--starts", type=int, default=3)
    _threads_arg(e, "the cores available")
    e.set_defaults(func=cmd_eval)

    try:
        from .importers.cli import add_import_subparser
    except ImportError:  # pragma: no cover - importers missing from a partial install
        pass
    else:
        add_import_subparser(sub)
    from .bench.cli import add_bench_subparser

    add_bench_subparser(sub)

    for ep in entry_points(group="lamp.commands"):
        try:
            ep.load()(sub)
        except Exception as ex:  # noqa: BLE001 - a broken plugin must not break the core CLI
            logging.getLogger(__name__).warning("plugin command %s unavailable: %s", ep.name, ex)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "clip_checkpoint", None):
        os.environ["LAMP_CLIP_CHECKPOINT"] = args.clip_checkpoint
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.command in ("build", "query", "eval", "update"):
            from .threads import set_threads

            role = "build" if args.command == "update" else args.command
            args.thread_choice = set_threads(role, getattr(args, "threads", None))
        return int(args.func(args) or 0)
    except LampError as e:
        print(f"lamp {args.command}: error [{e.code}]: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
