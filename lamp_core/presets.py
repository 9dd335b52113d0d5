"""The named presets of ``lamp sim``, ``lamp build`` and ``lamp bench paper``, in one table.

A preset is a size of site and the settings that go with it, as nerfstudio's method configs
pair a name with its config and a description: :data:`PRESETS` maps each name to the
simulator's :class:`lamp_core.sim.SimConfig` fields, the map build's settings and the
benchmark's sizes (``None`` where the name is not a preset of that command). The commands
build their configs from it (``lamp_core.sim.SIM_PRESETS``, ``lamp_core.build.BUILD_PRESETS``,
``lamp_core.bench.BENCH_PRESETS``) and the command line's ``--preset`` choices and help are
generated from it (:func:`names`, :func:`describe`).

This module holds plain data and imports nothing of the project, so the simulator, the build
and the benchmark can all read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

KINDS = ("sim", "build", "bench")


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    """One line for the command line's help."""
    sim: dict[str, Any] | None = None
    """``SimConfig`` fields (``preset`` is the name, ``site`` is ``sim-<name>``); None: no simulated site."""
    build: dict[str, Any] | None = None
    """``BuildConfig`` fields, with ``n_nodes`` (the ``SamplingConfig``'s) and ``train`` (a
    ``TRAIN_PRESETS`` name) plus ``train_overrides`` (its fields replaced); None: no build preset."""
    bench: dict[str, Any] | None = None
    """``BenchPreset`` fields (its sites are this preset's simulation, its map this preset's
    build); None: no benchmark preset."""


_TABLE = (
    Preset("tiny", "60 m x 60 m, 3 buildings, 8 objects, ~1.4k poses",
           # About a second to simulate.
           sim=dict(size_m=60.0, blocks_per_side=2, open_blocks=1, n_buildings=3, setback_m=(3.0, 4.5),
                    building_height_m=(6.0, 20.0), n_large=4, n_small=4, step_m=1.0, max_range_m=30.0),
           # Epoch counts, not time caps, bound training: a time cap makes the map depend on the load.
           build=dict(field_preset="small", n_nodes=120, train="small",
                      train_overrides=dict(epochs=80, patience=None)),
           bench=dict(starts=2, grid_sizes_m=(2.0,), figures=2, bootstrap=500)),
    Preset("small", "130 m x 130 m, 16 buildings, 20 objects, ~11k poses",
           # A few seconds to simulate.
           sim=dict(size_m=130.0, blocks_per_side=4, open_blocks=3, n_buildings=16, setback_m=(3.0, 5.0),
                    building_height_m=(6.0, 25.0), n_large=10, n_small=10, step_m=0.5, max_range_m=40.0),
           # The floor-plane grid field: on the tuning seed of `small` SR hard 45% -> 65% against the 4x256 PE
           # field at about the same bytes (benchmarks/results/tune_small_seed0.md). Not for campus: there
           # it fell to 45% / 20% against 62.5% / 30% (tune_campus_seed0.md).
           build=dict(field_preset="grid", n_nodes=600, train="small",
                      train_overrides=dict(epochs=60, patience=15)),
           bench=dict(starts=3)),
    Preset("campus", "340 m x 340 m, 64 buildings, 40 objects, > 50k poses",
           sim=dict(size_m=340.0, blocks_per_side=8, open_blocks=10, n_buildings=64, setback_m=(3.0, 8.0),
                    building_height_m=(8.0, 30.0), n_large=20, n_small=20, step_m=0.5, max_range_m=50.0),
           build=dict(field_preset="default", n_nodes=2000, train="default",
                      train_overrides=dict(epochs=70, batch_size=1024, patience=10)),
           # 240 present + 40 absent queries per row and seed; the 5 retrained rows (prior,
           # field size) on the first seed only, so that 3 seeds stay near an hour on 2 cores.
           bench=dict(starts=3, retrain_seeds=1)),
    Preset("city", "1 km x 1 km, 100 buildings, 60 objects, ~94k poses",
           # 10 x 10 blocks (~98 m), 30 large and 30 small objects, a 23.6 km route. Traversal density:
           # one robot pose per metre driven (4 cameras), ~94k poses, ~47k graph nodes before sampling:
           # sized so that simulate + build fit in about 15 min on 2 cores (half the campus's 0.5 m step,
           # which would double the poses).
           sim=dict(size_m=1000.0, blocks_per_side=10, open_blocks=20, n_buildings=100, setback_m=(3.0, 10.0),
                    building_height_m=(8.0, 40.0), n_large=30, n_small=30, step_m=1.0, max_range_m=50.0),
           # The NeRF-like field, 32k of ~47k nodes kept (>= 30k). Epochs bound the build (see
           # benchmarks/results/city_build.md for its time on 2 cores). 2% keyframes (1.5 MB): the
           # bundle stays within its 10 MB budget.
           build=dict(field_preset="default", n_nodes=32000, train="default",
                      train_overrides=dict(epochs=12, batch_size=2048, patience=None), keyframe_fraction=0.02),
           # One seed of the main rows (``--groups main``) on the shared 2-core, 24 GB machine in about
           # half an hour of one core. The dense grid's cell is 1 m, not campus's 0.5 m: its build
           # accumulates float32 sums over every cell of the 1 km x 1 km square before it keeps the observed
           # ones, 2000^2 x 384 x 4 B = 6.1 GB at 0.5 m (plus the observed cells' copies, ~10 GB a grid row),
           # 1.5 GB at 1 m (seed 1: 423k of the 1M cells observed, 333 MB at rest, 672 MB in RAM). 60 objects
           # x 2 phrasings x 3 starts = 360 present queries a row (and 10 absent: 60 of the 65 categories are
           # placed), as campus asks: queries are cheap next to the build and the grids' splats. Seed 1 took
           # 12 min wall, 435 s CPU, peak RSS 4.4 GB (docs/benchmarks/city).
           bench=dict(starts=3, grid_dense_cell_m=1.0, grid_sizes_m=(2.0, 4.0, 8.0), retrain_seeds=1)),
    Preset("building", "3 indoor levels of 57 m x 57 m, a lift and stairs, 12 objects a level",
           # One level of the 3-level indoor ``building`` (lamp_core.sim.building): corridors 3 m wide,
           # walled rooms and open halls, objects of an indoor catalogue.
           sim=dict(size_m=57.0, blocks_per_side=3, road_width_m=3.0, verge_m=1.5, open_blocks=2, n_buildings=8,
                    setback_m=(2.5, 3.5), building_height_m=(3.0, 3.0), n_large=6, n_small=6,
                    max_object_offset_m=4.5, success_radius_m=5.0, step_m=1.0, wander_m=0.2, max_range_m=20.0,
                    n_starts=6),
           # ~2.5k poses a level.
           build=dict(field_preset="small", n_nodes=250, train="small",
                      train_overrides=dict(epochs=80, patience=None))),
    Preset("default", "the library defaults (any capture)", build={}),
)

PRESETS: dict[str, Preset] = {p.name: p for p in _TABLE}
"""Every preset by name, in the table's order."""


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown preset kind {kind!r}; choose from {KINDS}")


def names(kind: str) -> list[str]:
    """Names of the presets of ``kind`` (``sim``, ``build`` or ``bench``), in the table's order."""
    _check_kind(kind)
    return [p.name for p in _TABLE if getattr(p, kind) is not None]


def fields(kind: str) -> dict[str, dict[str, Any]]:
    """``{name: fields}`` of the presets of ``kind`` (fresh dicts: the callers may pop from them)."""
    _check_kind(kind)
    return {p.name: dict(getattr(p, kind)) for p in _TABLE if getattr(p, kind) is not None}


def describe(kind: str) -> str:
    """The presets of ``kind`` with their descriptions, for a ``--preset`` help."""
    return "; ".join(f"{n}: {PRESETS[n].description}" for n in names(kind))
