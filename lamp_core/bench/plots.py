"""The paper benchmark's plots: success against memory at rest and in RAM, top-down routes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

KIND_COLOURS = {"implicit": "tab:red", "node": "tab:blue", "grid": "tab:green"}


def plot_memory(doc: dict, agg: dict, path: Path) -> None:
    """Success rate against memory at rest (left) and RAM at query time (right, where recorded)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(15, 5.5), sharey=True)
    seen: set[str] = set()
    names: list[str] = []
    for v in doc["variants"]:
        a = agg.get(v["key"])
        if a is None or v["key"] in seen or v["group"] not in ("main", "sizes", "field"):
            continue
        b, sr = (a.get("bytes_at_rest") or {}).get("mean"), a["all"]["success_rate"]
        if b is None or sr["mean"] is None:
            continue
        seen.add(v["key"])
        names.append(f"{len(names) + 1:>2}  {v['name']}")
        for ax, x in zip(axes, (b, (a.get("ram_bytes") or {}).get("mean"))):
            if x is None:
                continue
            ax.errorbar(x / 1e6, sr["mean"], yerr=sr["std"] or 0, fmt="o", color=KIND_COLOURS[v["kind"]], capsize=3)
            ax.annotate(str(len(names)), (x / 1e6, sr["mean"]), fontsize=8, xytext=(4, 3), textcoords="offset points")
    for ax, what in zip(axes, ("memory at rest", "RAM at query time")):
        for k, c in KIND_COLOURS.items():
            ax.plot([], [], "o", color=c, label=k)
        ax.set_xscale("log")
        ax.set_xlabel(f"{what} (MB, log scale)")
        ax.set_ylim(0, 1)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right")
    axes[0].set_ylabel("success rate (all queries)")
    fig.suptitle(f"success against memory — {doc['preset']}, seeds {', '.join(map(str, doc['seeds']))} "
                 "(simulated sensor)", fontsize=9)
    fig.text(0.75, 0.95, "\n".join(names), fontsize=7, va="top", family="monospace")
    fig.tight_layout(rect=(0, 0, 0.74, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_topdown(doc: dict, path_prefix: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    site = doc["figures"].get("_site")
    if not site:
        return []
    R = doc["success_radius_m"]
    methods = [(v["name"], doc["figures"][v["key"]]) for v in doc["variants"]
               if v["group"] == "main" and v["key"] in doc["figures"]]
    out = []
    for qn, (obj, text) in enumerate(zip(site["objects"], site["texts"])):
        n = len(methods)
        cols = min(n, 4)
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
        trav = np.asarray(site["traversal"])
        for i, (name, fig_data) in enumerate(methods):
            ax = axes[i // cols][i % cols]
            for x0, y0, x1, y1 in site["obstacles"]:
                ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.8", zorder=2))
            if len(trav):
                ax.plot(trav[:, 0], trav[:, 1], "-", color="0.6", lw=0.5)
            p = next((d for d in fig_data["paths"] if d["text"] == text), None)
            if p and p.get("map"):
                mp = np.asarray(p["map"], dtype=float)
                sc = ax.scatter(mp[:, 0], mp[:, 1], c=mp[:, 2], s=4, cmap="viridis", zorder=1)
                fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.01).ax.tick_params(labelsize=5)
            c = obj["center"]
            ax.add_patch(Circle(c, R, fill=False, ls="--", color="tab:green"))
            ax.plot(*c, "*", color="tab:green", ms=12, label="true object", zorder=4)
            if p:
                pts = np.asarray(p["path"])
                ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:blue", lw=1.5, label="route", zorder=3)
                ax.plot(*p["goal"], "X", color="tab:red" if not p["success"] else "tab:orange", ms=10, label="goal",
                        zorder=4)
            ax.plot(*site["start"], "o", color="k", ms=5, label="start", zorder=4)
            ax.set_title(f"{name}\n{'success' if p and p['success'] else 'failure'}", fontsize=8)
            ax.set_aspect("equal")
            b = site["bounds"]
            ax.set_xlim(b["min"][0], b["max"][0])
            ax.set_ylim(b["min"][1], b["max"][1])
            ax.tick_params(labelsize=6)
        for j in range(n, rows * cols):
            axes[j // cols][j % cols].axis("off")
        axes[0][0].legend(fontsize=6, loc="upper right")
        fig.suptitle(f"“{text}” — {obj['name']} (seed {site['seed']}, simulated sensor)", fontsize=10)
        fig.tight_layout()
        p_out = Path(f"{path_prefix}_{qn}.png")
        fig.savefig(p_out, dpi=100)
        plt.close(fig)
        out.append(p_out)
    return out
