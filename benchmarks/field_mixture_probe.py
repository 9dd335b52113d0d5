"""Does the field keep small things? The best cosine to each object's first phrasing over the capture
poses within 8 m of it (at most 400, seeded), for the raw capture embeddings (what the robot saw),
a one-component field and a mixture field (best component, no weight filter); the mixture's minor
weight there. A field-level check beside the planner's success rates (benchmarks/field_mixture.py).

    python benchmarks/field_mixture_probe.py CAPTURE BUNDLE_C1 BUNDLE_C2 OUT.json
"""

from __future__ import annotations

import json
import sys

import numpy as np


def main(cap_dir: str, b1: str, b2: str, out: str) -> None:
    import torch

    torch.set_num_threads(1)
    from lamp_core.bundle import load_bundle
    from lamp_core.capture import read_capture
    from lamp_core.encoders import get_encoder

    cap = read_capture(cap_dir)
    truth = json.loads((cap.root / "truth.json").read_text())
    enc = get_encoder(cap.encoder)
    maps = {1: load_bundle(b1), 2: load_bundle(b2)}
    P = cap.poses
    E = cap.embeddings / np.linalg.norm(cap.embeddings, axis=1, keepdims=True)
    rows = []
    for o in truth["objects"]:
        idx = np.where(np.linalg.norm(P[:, :2] - np.asarray(o["center"])[:2], axis=1) < 8.0)[0]
        if len(idx) > 400:
            idx = np.random.default_rng(0).choice(idx, 400, replace=False)
        z = enc.embed_text([o["queries"][0]])[0]
        z = z / np.linalg.norm(z)
        r = {"id": o["id"], "size": o["size_class"], "n": int(len(idx)), "views_best": float((E[idx] @ z).max())}
        for c, m in maps.items():
            mu, _, w = m.field.predict_mixture(P[idx])
            r[f"C{c}_best"] = float((mu @ z).max())
            if c > 1:
                r["minor_w_median"] = float(np.median(w.min(1)))
        rows.append(r)
    summary = {}
    for size in ("large", "small"):
        rs = [r for r in rows if r["size"] == size]
        summary[size] = {"objects": len(rs), **{k: float(np.mean([r[k] for r in rs])) for k in
                                                ("views_best", "C1_best", "C2_best")},
                         "minor_w_median": float(np.median([r["minor_w_median"] for r in rs])),
                         "C2_above_C1": float(np.mean([r["C2_best"] > r["C1_best"] for r in rs]))}
        print(size, summary[size])
    with open(out, "w") as f:
        json.dump({"capture": cap_dir, "bundles": [b1, b2], "summary": summary, "objects": rows}, f, indent=1)


if __name__ == "__main__":
    main(*sys.argv[1:5])
