"""Answers byte for byte: record a fixed set of query answers, compare them after a change.

A refactor that must not change behaviour (issue: one query path) is checked with this: the same
bundles, the same queries, through ``lamp query --batch`` (the CLI is the stable door: it runs the
query contract the service runs). Every answer is normalised (its ``query_id``, ``timing_ms`` and
the ``nav_path`` stamps differ between runs by design) and written as canonical JSON; the record
keeps each answer's sha256 and the whole answers beside it.

    python benchmarks/answer_snapshot.py record --cache .lamp/answers   # builds tiny, small, building once
    python benchmarks/answer_snapshot.py compare --cache .lamp/answers  # exit 1 on any difference

Queries per site: every goal text of the simulator's truth (up to ``--texts``) from its first starts,
with default options, plus ``detail: full``, ``fine: true`` and embedding goals on a few, so lean and
full answers, the fine stage and every site door are covered.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SITES = {"tiny": ("tiny", 0), "small": ("small", 0), "building": ("building", 1)}


def _run(cmd: list[str], **kw) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "LAMP_TORCH_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, **kw)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return r.stdout


def lamp(*args: str) -> str:
    return _run([sys.executable, "-m", "lamp_core.cli", *args])


def ensure_site(cache: Path, name: str) -> tuple[Path, Path]:
    """``(bundle or site dir, truth.json)`` of a site, simulated and built once into ``cache``."""
    preset, seed = SITES[name]
    cap, out = cache / f"{name}-cap", cache / f"{name}-maps"
    if not (out / "bundle.json").is_file() and not (out / "site.yaml").is_file():
        lamp("sim", "--preset", preset, "--seed", str(seed), "--out", str(cap))
        lamp("build", str(cap), "--out", str(out), "--preset", preset, "--threads", "1", "--quiet")
    truth = cap / "truth.json"
    return out, truth


def queries(truth: dict, texts: int, level: str) -> list[dict]:
    objs = [o for o in truth.get("objects", []) if o.get("queries")][:texts]
    starts = truth.get("starts") or [[0.0, 0.0, 0.0, 0.0]]
    out = []
    for i, o in enumerate(objs):
        s = starts[i % len(starts)]
        start = {"level_name": level, "position": {"x": s[0], "y": s[1], "z": 0.0},
                 "yaw": s[3] if len(s) > 3 else 0.0}
        item = {"text": o["queries"][0], "start": start}
        out.append(item)
        if i % 4 == 1:
            out.append({**item, "options": {"detail": "full"}})
        if i % 4 == 2:
            out.append({**item, "options": {"fine": True, "detail": "full"}})
        if i % 4 == 3:
            out.append({**item, "options": {"keyframes": False, "return_node_scores": True}})
    return out


def normalise(a: dict) -> dict:
    """The answer without what differs between runs by design."""
    a = json.loads(json.dumps(a))
    a.pop("query_id", None)
    a.pop("timing_ms", None)

    def strip(path: dict | None) -> None:
        if isinstance(path, dict):
            path.get("header", {}).pop("stamp", None)
    strip(a.get("nav_path"))
    for leg in a.get("legs") or []:
        strip(leg.get("nav_path"))
    return a


def snapshot(cache: Path, texts: int) -> dict:
    out = {}
    for name in SITES:
        target, truth_p = ensure_site(cache, name)
        truth = json.loads(truth_p.read_text())
        level = truth.get("level") or "L1"  # the building's drive starts on L1, at the lift
        batch = cache / f"{name}-queries.jsonl"
        qs = queries(truth, texts, level)
        batch.write_text("".join(json.dumps(q) + "\n" for q in qs))
        args = ["query", str(target), "--batch", str(batch)]
        if (target / "site.yaml").is_file():
            args += ["--level", level]
        answers = [normalise(json.loads(line)) for line in lamp(*args).splitlines() if line.strip()]
        canon = [json.dumps(a, sort_keys=True, separators=(",", ":")) for a in answers]
        out[name] = {"queries": qs, "sha256": [hashlib.sha256(c.encode()).hexdigest() for c in canon],
                     "answers": answers}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=["record", "compare"])
    ap.add_argument("--cache", type=Path, default=ROOT / ".lamp" / "answers")
    ap.add_argument("--texts", type=int, default=12)
    args = ap.parse_args(argv)
    args.cache.mkdir(parents=True, exist_ok=True)
    rec = args.cache / "record.json"
    snap = snapshot(args.cache, args.texts)
    if args.mode == "record":
        rec.write_text(json.dumps(snap))
        for name, s in snap.items():
            print(f"{name}: recorded {len(s['sha256'])} answers")
        return 0
    old = json.loads(rec.read_text())
    bad = 0
    for name, s in snap.items():
        o = old[name]
        if o["queries"] != s["queries"]:
            raise SystemExit(f"{name}: the query set differs from the record's")
        diff = [i for i, (a, b) in enumerate(zip(o["sha256"], s["sha256"])) if a != b]
        diff += list(range(min(len(o["sha256"]), len(s["sha256"])), max(len(o["sha256"]), len(s["sha256"]))))
        bad += len(diff)
        print(f"{name}: {len(s['sha256']) - len(diff)} of {len(s['sha256'])} answers identical byte for byte"
              + (f"; differ: {diff[:10]}" if diff else ""))
        for i in diff[:2]:
            a, b = o["answers"][i] if i < len(o["answers"]) else None, s["answers"][i] if i < len(s["answers"]) else None
            keys = sorted(k for k in set(a or {}) | set(b or {}) if (a or {}).get(k) != (b or {}).get(k))
            print(f"  answer {i}: fields that differ: {keys}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
