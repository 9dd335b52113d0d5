"""The simulator's held-out vocabulary: other words for the same categories, new categories placed."""

from __future__ import annotations

import re

import numpy as np
import pytest

from lamp_core.errors import ConfigError
from lamp_core.sim import CATALOGUE, LARGE_CATEGORIES, SMALL_CATEGORIES, build_world, sim_config
from lamp_core.sim.catalogue import FACADES, OPEN_GROUNDS, ROAD_GROUND, SIDEWALK_GROUND
from lamp_core.sim.truth import absent_queries
from lamp_core.sim.vocabulary import HELDOUT_CATEGORIES, HELDOUT_QUERIES, heldout_swaps, vocabulary_catalogue

TUNING_PHRASES = [q for c in CATALOGUE for q in c.queries]
HELDOUT_PHRASES = [q for qs in HELDOUT_QUERIES.values() for q in qs] + [q for c in HELDOUT_CATEGORIES
                                                                         for q in c.queries]


def _tokens(s: str) -> frozenset[str]:
    return frozenset(re.findall(r"[a-z0-9]+", s.lower()))


def test_heldout_phrasings_never_overlap_the_tuning_ones():
    tuning_exact = {q.strip().lower() for q in TUNING_PHRASES}
    tuning_tokens = {_tokens(q) for q in TUNING_PHRASES}
    assert len(HELDOUT_PHRASES) >= 2 * len(CATALOGUE)
    for q in HELDOUT_PHRASES:
        assert q.strip().lower() not in tuning_exact, q
        assert _tokens(q) not in tuning_tokens, q
    # Two distinct phrasings per category, none repeated across the held-out set either.
    assert len({q.lower() for q in HELDOUT_PHRASES}) == len(HELDOUT_PHRASES)
    assert set(HELDOUT_QUERIES) == {c.name for c in CATALOGUE}
    assert all(len(qs) == 2 and qs[0] != qs[1] for qs in HELDOUT_QUERIES.values())


def test_heldout_phrasings_are_not_the_sensor_descriptions():
    descs = [c.description for c in (*CATALOGUE, *HELDOUT_CATEGORIES)]
    descs += [ROAD_GROUND, SIDEWALK_GROUND, *OPEN_GROUNDS, *FACADES]
    d_exact, d_tokens = {d.lower() for d in descs}, {_tokens(d) for d in descs}
    for q in HELDOUT_PHRASES:
        assert q.lower() not in d_exact and _tokens(q) not in d_tokens, q


def test_new_categories_are_absent_from_the_tuning_catalogue():
    tuning_names = {c.name for c in CATALOGUE}
    tuning_descs = {c.description.lower() for c in CATALOGUE}
    assert {c.size_class for c in HELDOUT_CATEGORIES} == {"large", "small"}
    for c in HELDOUT_CATEGORIES:
        assert c.name not in tuning_names and c.description.lower() not in tuning_descs
        assert (c.volume >= 1.0) == (c.size_class == "large"), c.name
        assert len(c.queries) == 2
    assert len({c.name for c in HELDOUT_CATEGORIES}) == len(HELDOUT_CATEGORIES)


@pytest.mark.parametrize("preset", ["tiny", "small", "campus"])
def test_heldout_world_places_new_categories_and_asks_heldout_phrasings(preset):
    tune = build_world(sim_config(preset, 1))
    held = build_world(sim_config(preset, 1, vocabulary="heldout"))
    new = {c.name for c in HELDOUT_CATEGORIES}
    cfg = sim_config(preset, 1)
    names = [o.name for o in held.objects]
    assert len(names) == len(set(names)) == cfg.n_large + cfg.n_small
    placed_new = [n for n in names if n in new]
    assert len(placed_new) == heldout_swaps(cfg.n_large) + heldout_swaps(cfg.n_small) > 0
    assert not any(o.name in new for o in tune.objects)
    by_name = {c.name: c for c in vocabulary_catalogue("heldout")}
    for o in held.objects:
        assert o.queries == by_name[o.name].queries  # held-out phrasings
        assert o.description == by_name[o.name].description  # the sensor sees what it always saw
    # The catalogue categories the held-out site kept are the tuning site's draw (a stream of its own).
    kept = {n for n in names if n not in new}
    assert kept <= {o.name for o in tune.objects}
    # Its absent targets are phrased held out too, and may be new categories.
    cfgh = sim_config(preset, 1, vocabulary="heldout")
    heldout_set = set(HELDOUT_PHRASES)
    for a in absent_queries(cfgh, held):
        assert a["name"] not in names and set(a["queries"]) <= heldout_set


def test_tuning_vocabulary_is_unchanged():
    w = build_world(sim_config("tiny", 0))
    cats = {c.name: c for c in CATALOGUE}
    assert all(o.queries == cats[o.name].queries for o in w.objects)
    large = {c.name for c in LARGE_CATEGORIES}
    small = {c.name for c in SMALL_CATEGORIES}
    assert all(o.name in large | small for o in w.objects)
    assert vocabulary_catalogue("tuning") is CATALOGUE


def test_unknown_vocabulary_is_refused():
    with pytest.raises(ConfigError, match="vocabulary"):
        sim_config("tiny", 0, vocabulary="other")
    assert np.isfinite(sim_config("tiny", 0, vocabulary="heldout").size_m)
