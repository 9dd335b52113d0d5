"""The keyframe memory's choice of poses, for one- and two-component fields, on one seed.

The build keeps the capture poses the trained field fits worst (``lamp_core.keyframes``). The
choice needs only the field and the capture, so this re-chooses the keyframes of already built
bundles (``--bundle LABEL=DIR``, e.g. the bench preset's ``C=1`` and ``C=2`` builds of
``benchmarks/field_mixture.py``) with each ``--choices`` entry and asks the default map's row
(field + keyframes) of the bench (``lamp_core.bench.run.SeedRun``: the bench preset's queries,
starts and scoring), beside each bundle's field-only row and the dense node map:

- ``dominant``: today's choice (the components a query scores; a bundle's own keyframes, checked);
- ``best``: a mixture field's pose rated by its best component, so that the views its minor
  component explains (and a dominant-scored query never sees) do not take the memory's places;
- ``...+spread``: worst first, skipping a pose within ``--spread-m`` of a kept keyframe whose
  embedding it nearly repeats (cosine > ``--spread-cos``); the same count;

each at every ``--margins`` value of ``PlannerConfig.keyframe_margin`` (default 0 only).

A choice is what ``BuildConfig(keyframe_fit=..., keyframe_spread_m=...)`` builds (the same
functions, the same field), without training again. Choose on the tuning seeds 0 and 4; pool seeds
with ``benchmarks/field_mixture_pool.py`` (this writes its per-seed format).

    python benchmarks/keyframe_selection.py --preset campus --seed 0 --capture CAP --work W \\
        --bundle C=1=DIR1 --bundle C=2=DIR2 --name campus_seed0_keyframes

Writes ``benchmarks/results/field_mixture_<name>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from field_mixture import add_paired, asked_row, output_args, render, seed_doc, seed_run, write_doc  # noqa: E402

DEFAULT_ROW = "default map (field + keyframes)"
FIELD_ROW = "field only"


def parse_choice(token: str) -> tuple[str, bool]:
    """``"dominant"``, ``"best"``, ``"dominant+spread"`` or ``"best+spread"`` as ``(fit, spread)``."""
    fit, _, extra = token.strip().partition("+")
    if fit not in ("dominant", "best") or extra not in ("", "spread"):
        raise ValueError(f"choice {token!r}: expected dominant or best, optionally +spread")
    return fit, extra == "spread"


def choice_label(bundle_label: str, fit: str, spread: bool) -> str:
    """The build label of a choice's row: the bundle's own label for today's choice (so the row pairs
    with the same build's row of other results), else ``"<label>, keyframes <fit>[+spread]"``."""
    if fit == "dominant" and not spread:
        return bundle_label
    return f"{bundle_label}, keyframes {fit}" + ("+spread" if spread else "")


def margin_label(label: str, margin: float) -> str:
    """A row's build label with a keyframe margin other than the planner's default 0 appended."""
    return label if margin == 0 else f"{label}, margin {margin:g}"


def fp16_rows(emb: np.ndarray) -> np.ndarray:
    """Unit rows as the bundle stores and loads them (fp16, renormalised in float32)."""
    e = np.asarray(emb, np.float32)
    e = (e / np.linalg.norm(e, axis=1, keepdims=True)).astype(np.float16).astype(np.float32)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def render_choices(doc: dict) -> str:
    """The markdown report: the rows and pairs (``field_mixture.render``) and each choice's kept poses."""
    lines = ["", f"Keyframe choices (spread: {doc['spread_m']:g} m, cosine > {doc['spread_cos']:g}; the same count):",
             "", "| build | count | shared with today's | kept poses' mean dominant fit | kept poses a minor "
             "component explains |", "|---|---:|---:|---:|---:|"]
    for ch in doc["choices"]:
        lines.append(f"| {ch['build']} | {ch['count']} | {ch['overlap_with_today']} | "
                     f"{ch['dominant_fit_mean_kept']:.4f} | {ch['minor_explained_kept']} |")
    return render(doc).replace("# vMF mixture head", "# Keyframe choice") + "\n".join(lines) + "\n"


def stored_rows(poses: np.ndarray, kf_poses: np.ndarray) -> np.ndarray:
    """The capture rows ``[M]`` (sorted) of a bundle's keyframe poses (stored as float32: the nearest
    capture pose, which must lie within 1 mm)."""
    from scipy.spatial import cKDTree

    d, rows = cKDTree(np.asarray(poses, np.float64)).query(np.asarray(kf_poses, np.float64))
    if len(d) and float(np.max(d)) > 1e-3:
        raise SystemExit(f"a keyframe pose is {float(np.max(d)):.3g} from every capture pose: another capture")
    return np.sort(np.asarray(rows, np.int64))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capture", type=Path, default=None, help="the seed's simulated capture (with truth.json)")
    ap.add_argument("--preset", default="campus")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--bundle", action="append", required=True, metavar="LABEL=DIR",
                    help="a built bundle of this seed (LABEL e.g. C=1, C=2; the first is the reference)")
    ap.add_argument("--choices", default="dominant,best,dominant+spread,best+spread")
    ap.add_argument("--margins", default="0", help="PlannerConfig.keyframe_margin values each choice is asked with "
                                                   "(a keyframe becomes the goal when it beats the field by more)")
    ap.add_argument("--spread-m", type=float, default=2.0)
    ap.add_argument("--spread-cos", type=float, default=0.95)
    ap.add_argument("--no-dense", action="store_true")
    output_args(ap)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    sr = seed_run(args.preset, args.seed, args.work, args.capture, args.threads)
    # lamp_core after seed_run set torch's threads; the tests import this module's helpers without it.
    from lamp_core.bench.config import Variant, canonical
    from lamp_core.bundle import load_bundle
    from lamp_core.keyframes import field_fit, select_keyframes

    poses, emb = sr.capture.poses, sr.emb
    bundles = [(lab, Path(d)) for lab, d in (b.rsplit("=", 1) for b in args.bundle)]
    choices = [parse_choice(c) for c in args.choices.split(",")]
    margins = [float(x) for x in args.margins.split(",")]
    doc = seed_doc(sr, args.preset, args.seed, args.capture, build_extra={}, builds=[], choices=[],
                   spread_m=args.spread_m, spread_cos=args.spread_cos)
    answers: dict[tuple[str, str], list[dict]] = {}

    def record(name: str, label: str, method, info: dict, **kw) -> None:
        row, answers[name, label] = asked_row(sr, method, info, row=name, build=label, **kw)
        doc["rows"].append(row)

    dense = Variant("Node dense (every capture pose)", "main", "node", baseline={"nodes": "dense"})
    for bi, (label, path) in enumerate(bundles):
        m = load_bundle(path)
        c = int(getattr(m.field.cfg, "components", 1))
        build = {"field_overrides": {"components": c}} if c > 1 else {}
        sr._maps[canonical(build)] = m
        sr.builds[canonical(build)] = {"build": build, "bundle": str(path), "build_s": None, "cached": True}
        if bi == 0 and not args.no_dense:
            nm, info = sr.prepare(dense, {}, {}, {})
            record(dense.name, dense.name, nm, info)
        tr = m.meta.get("training") or {}
        facts = {"components": c, "bundle": str(path), "epochs_run": tr.get("epochs_run"),
                 "best_epoch": tr.get("best_epoch"), "val_nll": tr.get("val_nll")}
        v = Variant(FIELD_ROW, "coarse", "implicit", planner={"keyframes": False}, without=("keyframes",))
        lm, info = sr.prepare(v, build, {}, {"keyframes": False})
        doc["builds"].append(label)
        record(FIELD_ROW, label, lm, info, **facts)
        stored = m.keyframes
        count = len(stored[0]) if stored is not None else 0
        fits = {k: field_fit(m.field, poses, emb, fit=k) for k in ("dominant", "best")}
        seen: dict[bytes, str] = {}
        base_idx = None
        for fit_kind, spread in choices:
            idx = select_keyframes(fits[fit_kind], count, poses, emb, spread_m=args.spread_m if spread else 0.0,
                                   spread_cos=args.spread_cos)
            clabel = choice_label(label, fit_kind, spread)
            if base_idx is None and fit_kind == "dominant" and not spread:
                # Today's choice is the bundle's own keyframes; re-made from the field they must agree
                # (up to poses at the cut whose fit moved in the last float digits).
                base_idx = stored_rows(poses, stored[0]) if stored is not None else np.zeros(0, np.int64)
                shared = int(np.isin(idx, base_idx).sum())
                print(f"{label}: today's choice re-made shares {shared} of {len(idx)} with the bundle's", flush=True)
                if shared < 0.99 * len(idx):
                    raise SystemExit(f"{label}: the re-made keyframes differ from {path}'s; not the same build")
                idx = base_idx
            key = idx.tobytes()
            if key in seen:  # e.g. "best" on a one-component field
                print(f"{clabel}: the same keyframes as {seen[key]}; not asked again", flush=True)
                continue
            seen[key] = clabel
            m.keyframes = stored if idx is base_idx else (poses[idx], fp16_rows(emb[idx]))
            dfit = fits["dominant"]
            ch = {"build": clabel, "fit": fit_kind, "spread": spread, "count": int(len(idx)),
                  "overlap_with_today": None if base_idx is None else int(np.isin(idx, base_idx).sum()),
                  "dominant_fit_mean_kept": float(dfit[idx].mean()),
                  "minor_explained_kept": int((fits["best"][idx] > dfit[idx] + 1e-6).sum())}
            doc["choices"].append(ch)
            print(json.dumps(ch), flush=True)
            for mg in margins:
                planner = {"keyframe_margin": mg} if mg else {}
                lm, info = sr.prepare(Variant(DEFAULT_ROW, "coarse", "implicit", planner=planner), build, {}, planner)
                mlabel = margin_label(clabel, mg)
                record(DEFAULT_ROW, mlabel, lm, info, keyframe_margin=mg, **facts)
                if mlabel != label:
                    doc["builds"].append(mlabel)
        m.keyframes = stored
    first = doc["builds"][0]
    for (name, label), rows in answers.items():
        if name == dense.name:
            continue
        own = label.split(",")[0]  # a new choice or margin: also against its bundle's own keyframes
        refs = [r for r in dict.fromkeys([first, own]) if r != label] + [dense.name]
        for ref in refs:
            add_paired(doc, name, label, ref, rows, answers.get((dense.name if ref == dense.name else name, ref)))
    write_doc(doc, args.out_dir, args.name, "benchmarks/keyframe_selection.py", argv, t0, render_choices)
    return 0


if __name__ == "__main__":
    sys.exit(main())
