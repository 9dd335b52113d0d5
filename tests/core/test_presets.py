"""The presets table (lamp_core.presets) and the benchmark presets built from it."""

from __future__ import annotations

import math

from lamp_core import presets
from lamp_core.bench.claims import dense_grid
from lamp_core.bench.config import BENCH_PRESETS, FIELD_ONLY, HEADLINE, OBJECT_GRID, PAPER_LAMP, default_variants
from lamp_core.bench.run import variant_key
from lamp_core.build import BuildConfig
from lamp_core.gridmap import MAX_GRID_BUILD_BYTES


def test_every_bench_preset_has_a_site_and_a_build():
    for name in presets.names("bench"):
        p = presets.PRESETS[name]
        assert p.sim is not None and p.build is not None, name
    assert "city" in presets.names("bench") and "city" in presets.describe("bench")


def test_city_bench_runs_the_main_rows():
    preset = BENCH_PRESETS["city"]
    vs = [v for v in default_variants(preset) if v.group == "main"]
    names = {v.name for v in vs}
    assert {HEADLINE, PAPER_LAMP, FIELD_ONLY, "Node dense (every capture pose)",
            "Node sparse (memory-matched, LAMP nodes)", "Node sparse (memory-matched, random nodes)",
            "Grid sparse (memory-matched)", f"{OBJECT_GRID} sparse (memory-matched)",
            "Grid dense (1 m)", f"{OBJECT_GRID} dense (1 m)"} <= names
    assert all(v.baseline.get("precision", "fp16") == "fp16" for v in vs)
    # the claim "the dense grid beats implicit" finds the city's dense grid by its role, not its label
    doc = {"variants": [{**v.to_dict(), "key": str(i)} for i, v in enumerate(vs)]}
    assert dense_grid(doc)["name"] == "Grid dense (1 m)"


def test_city_dense_grid_fits_the_machine():
    """The dense grid's build accumulates float32 sums over every cell of the site's square:
    the city's cell keeps that near 1.5 GB (0.5 m would be 6.1 GB)."""
    preset = BENCH_PRESETS["city"]
    size = presets.PRESETS["city"].sim["size_m"]
    cells = math.ceil(size / preset.grid_dense_cell_m) ** 2
    need = cells * 384 * 4  # MiniLM's 384 dimensions, float32
    assert need <= 2e9 < MAX_GRID_BUILD_BYTES
    assert math.ceil(size / 0.5) ** 2 * 384 * 4 > 6e9


def test_field_only_row_is_the_coarse_tables_row_without_keyframes():
    preset = BENCH_PRESETS["campus"]
    base = BuildConfig.preset(preset.build_preset)
    by = {v.name: v for v in default_variants(preset)}
    field_only, coarse = by[FIELD_ONLY], by["without the keyframe memory"]
    assert field_only.group == "main" and field_only.without == ("keyframes",)
    assert variant_key(field_only, base) == variant_key(coarse, base)  # one measurement, two labels
    assert variant_key(field_only, base) != variant_key(by[HEADLINE], base)
