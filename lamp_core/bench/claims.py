"""The paper's comparative claims, each "a beats b", measured as paired differences of success
rate with a directional verdict (:func:`verdict`)."""

from __future__ import annotations

from .config import HEADLINE
from .stats import aggregate, paired_difference


BEST_EQUAL_MEMORY = "the best memory-matched baseline"
"""Claim 1's row b: whichever memory-matched node or grid row (matched to the headline row's
bytes) has the highest SR on easy objects (:func:`best_equal_memory`)."""

DENSE_GRID = "the dense grid"
"""Claim 3's row a: the main table's image-level grid at the preset's dense cell (``Grid dense (0.5 m)``
on campus, ``Grid dense (1 m)`` on city: :func:`dense_grid`)."""

CLAIMS = (
    # (claim "a beats b", row a, row b, the paper's SR easy a - b)
    ("implicit beats the best memory-matched baseline", HEADLINE, BEST_EQUAL_MEMORY, 0.67 - 0.41),
    ("implicit beats the memory-matched sparse grid", HEADLINE, "Grid sparse (memory-matched)", 0.67 - 0.08),
    ("the dense grid beats implicit (at many times its memory)", DENSE_GRID, HEADLINE, 0.83 - 0.67),
    ("implicit beats the dense node map (the paper: on a par)", HEADLINE, "Node dense (every capture pose)",
     0.67 - 0.67),
    ("LAMP's score (all three) beats random nodes for the implicit map", "all three", "RN", 0.51 - 0.48),
)


def verdict(ci: tuple[float, float] | list[float] | None) -> str:
    """The verdict on "a beats b" from the 95% interval of the paired difference a − b: ``yes``
    when it lies above 0, ``no`` when it lies below 0, ``tie`` when it holds 0 (or is unknown)."""
    if not ci:
        return "tie"
    lo, hi = ci
    return "yes" if lo > 0 else ("no" if hi < 0 else "tie")


def paper_verdict(diff: float) -> str:
    """What the paper's table says of "a beats b" (it gives no intervals): ``yes`` for a positive
    difference, ``no`` for a negative one, ``tie`` for none."""
    return "yes" if diff > 0 else ("no" if diff < 0 else "tie")


def is_memory_matched(v: dict) -> bool:
    """A node or grid row matched to the headline row's bytes (fp16, the default target)."""
    b = v.get("baseline") or {}
    return (v["kind"] in ("node", "grid") and (b.get("nodes") == "memory" or b.get("cell_m") == "memory")
            and b.get("precision", "fp16") == "fp16" and b.get("match", "implicit") == "implicit")


def best_equal_memory(doc: dict, agg: dict) -> dict | None:
    """The main-table memory-matched baseline with the highest SR on easy objects (ties: the
    higher SR on all queries, then the first row)."""
    best, key = None, None
    for v in doc["variants"]:
        a = agg.get(v["key"])
        if v["group"] != "main" or not is_memory_matched(v) or a is None or a["easy"]["success_rate"]["mean"] is None:
            continue
        k = (a["easy"]["success_rate"]["mean"], a["all"]["success_rate"]["mean"] or 0.0)
        if key is None or k > key:
            best, key = v, k
    return best


def dense_grid(doc: dict) -> dict | None:
    """The main table's dense image-level grid: its first grid row at a fixed cell size (not
    memory-matched) that splats the image-level embeddings at fp16."""
    for v in doc["variants"]:
        b = v.get("baseline") or {}
        if v["group"] == "main" and v["kind"] == "grid" and isinstance(b.get("cell_m"), (int, float)) \
                and b.get("observe", "image") == "image" and b.get("precision", "fp16") == "fp16":
            return v
    return None


def claims_table(doc: dict, agg: dict | None = None) -> list[str]:
    """The paper's comparative claims, each "a beats b", measured here as paired SR differences
    (easy objects, as the paper's headline numbers; all queries beside); the verdict is
    :func:`verdict` of the easy-object interval."""
    agg = aggregate(doc) if agg is None else agg
    names: dict[str, str] = {}
    for v in doc["variants"]:
        if v["kind"] == "implicit" or v["group"] != "samplers":
            names.setdefault(v["name"], v["key"])
    best = best_equal_memory(doc, agg)
    if best is not None:
        names[BEST_EQUAL_MEMORY] = best["key"]
    dense = dense_grid(doc)
    if dense is not None:
        names[DENSE_GRID] = dense["key"]
    lines = ["| claim: a beats b | paper: SR easy difference | paper says | measured: SR easy difference (95% CI) | "
             "measured: SR all difference (95% CI) | verdict (easy) | agrees with the paper? |",
             "|---|---|---|---|---|---|---|"]
    for claim, a, b, paper in CLAIMS:
        if a not in names or b not in names:
            continue
        de, da = (paired_difference(doc, names[a], names[b], sub) for sub in ("easy", "all"))
        if de is None or da is None:
            continue

        def cell(d):
            return f"{d['diff']:+.2f} [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}]" if d["ci"] else f"{d['diff']:+.2f}"

        text = f"{claim} ({best['name']})" if b == BEST_EQUAL_MEMORY else (
            f"{claim} ({dense['name']})" if a == DENSE_GRID else claim)
        got, said = verdict(de["ci"]), paper_verdict(round(paper, 6))
        lines.append(f"| {text} | {paper:+.2f} | {said} | {cell(de)} | {cell(da)} | {got} | "
                     f"{'yes' if got == said else 'no'} |")
    return lines
