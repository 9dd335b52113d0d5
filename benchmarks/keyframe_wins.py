"""Where the keyframe memory's goals come from, per bundle: field or keyframe, right or wrong.

For each present query of a simulated site (the bench preset's phrasings of each object, no starts),
the coarse stage's rule (``Planner._coarse``, margin 0): the best keyframe becomes the goal when its
score beats the field's best coarse score (nodes and edge support points, every heading). Per size
class: how often the field's best pose is within the success radius of the object, how often a
keyframe wins and whether it is right, and how often a right keyframe beats the field. Evaluation
only (reads truth.json); no route, so "right" is the coarse goal's distance, not the bench's success.

    python benchmarks/keyframe_wins.py CAPTURE C=1=BUNDLE1 C=2=BUNDLE2
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lamp_core.bench.config import BENCH_PRESETS  # noqa: E402 - after the path insert
from lamp_core.bundle import load_bundle  # noqa: E402
from lamp_core.coarse import keyframe_scores  # noqa: E402
from lamp_core.encoders import get_encoder, normalize_rows  # noqa: E402


def wins(lm, truth: dict, queries_per_object: int) -> dict:
    """``{size class: figures}`` of map ``lm`` (a loaded bundle) on the objects of ``truth``."""
    items = [(o, q) for o in truth["objects"] for q in o["queries"][:queries_per_object]]
    r = float(truth["success_radius_m"])
    Z = normalize_rows(np.asarray(get_encoder(lm.meta["encoder"]).embed_text([q for _, q in items]), np.float32)).T
    pl = lm.planner
    HS, SS = pl._coarse_scores(Z)  # [K, H, B], [S, H, B]
    hn = HS.max(1)
    sn = SS.max(1) if len(SS) else np.full((1, Z.shape[1]), -np.inf)
    on_node = hn.max(0) >= sn.max(0)
    best = np.maximum(hn.max(0), sn.max(0))
    fxy = np.where(on_node[:, None], pl.node_pos[hn.argmax(0), :2],
                   pl.sup_pos[sn.argmax(0), :2] if len(SS) else 0.0)
    ks = keyframe_scores(pl.kf_emb, Z)  # [M, B]
    kxy = pl.kf_poses[ks.argmax(0), :2]
    cxy = np.array([o["center"][:2] for o, _ in items])
    size = np.array([o["size_class"] for o, _ in items])
    win = ks.max(0) > best
    k_right = np.linalg.norm(kxy - cxy, axis=1) <= r
    f_right = np.linalg.norm(fxy - cxy, axis=1) <= r
    near = np.linalg.norm(pl.kf_poses[:, None, :2] - cxy[None], axis=2) <= r  # [M, B]
    right_beats = ((ks > best[None]) & near).any(0)
    out = {}
    for cls in ("large", "small"):
        m = size == cls
        out[cls] = {"queries": int(m.sum()), "field_right": float(f_right[m].mean()),
                    "keyframe_wins": float(win[m].mean()), "keyframe_wins_right": float((win & k_right)[m].mean()),
                    "keyframe_wins_wrong": float((win & ~k_right)[m].mean()),
                    "goal_right": float(np.where(win, k_right, f_right)[m].mean()),
                    "a_right_keyframe_beats_the_field": float(right_beats[m].mean()),
                    "field_best_median": float(np.median(best[m])), "keyframe_best_median": float(np.median(ks.max(0)[m]))}
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    torch.set_num_threads(1)
    args = sys.argv[1:] if argv is None else argv
    truth = json.loads((Path(args[0]) / "truth.json").read_text())
    for label, path in (a.rsplit("=", 1) for a in args[1:]):
        res = wins(load_bundle(path), truth, BENCH_PRESETS["campus"].queries_per_object)
        for cls, fig in res.items():
            print(json.dumps({"bundle": label, "class": cls, **{k: round(v, 3) for k, v in fig.items()}}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
