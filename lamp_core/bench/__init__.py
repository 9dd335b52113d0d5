"""``lamp bench paper``: the paper's comparisons on simulated sites, in one command.

Grid and node baselines (dense, memory-matched, count-matched), the node-selection study,
ablations of the implicit map's coarse stage, fine stage, prior and field size, absent
targets, several seeds with intervals. See :mod:`.config` (what runs), :mod:`.run` (how)
and :mod:`.report` (what is written).
"""

from .config import BENCH_PRESETS, GROUPS, BenchPreset, Variant, default_variants
from .report import aggregate, write_report
from .run import run_bench

__all__ = ["BENCH_PRESETS", "GROUPS", "BenchPreset", "Variant", "aggregate", "default_variants", "run_bench",
           "write_report"]
