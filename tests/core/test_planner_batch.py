"""Batched planning against a per-query loop: same answers, failures stay with their query."""

from __future__ import annotations

import numpy as np
import pytest

from lamp_core.errors import QueryError
from lamp_core.geometry import camera_quat_from_yaw


@pytest.fixture(scope="module")
def tiny_map(tiny_site):
    from lamp_core.bundle import load_bundle

    return load_bundle(tiny_site["bundle"], evaluation=False)


@pytest.fixture(scope="module")
def goals(tiny_map, tiny_site):
    from lamp_core.encoders import get_encoder

    enc = get_encoder(tiny_map.encoder_id)
    texts = [q for o in tiny_site["truth"]["objects"] for q in o["queries"][:1]]
    return np.asarray(enc.embed_text(texts), dtype=np.float32)


def _starts(truth) -> list[np.ndarray]:
    return [np.concatenate([s[:3], camera_quat_from_yaw(s[3])]) for s in truth["starts"]]


def _same(a, b) -> None:
    assert a.goal_node == b.goal_node and a.start_node == b.start_node
    assert a.coarse_nodes == b.coarse_nodes
    assert [c.node for c in a.candidates] == [c.node for c in b.candidates]
    np.testing.assert_allclose(a.goal_pose, b.goal_pose, atol=1e-5)
    np.testing.assert_allclose(a.fine_poses, b.fine_poses, atol=1e-5)
    np.testing.assert_allclose(a.coarse_waypoints, b.coarse_waypoints, atol=1e-9)
    np.testing.assert_allclose(a.node_scores, b.node_scores, atol=1e-5)
    assert a.goal_score == pytest.approx(b.goal_score, abs=1e-5)
    assert a.goal_kappa == pytest.approx(b.goal_kappa, rel=1e-4)
    assert a.confidence == pytest.approx(b.confidence, abs=1e-5) and a.found == b.found


def test_batched_answers_equal_unbatched(tiny_map, goals, tiny_site):
    p = tiny_map.planner
    base = p.config
    options = [base, base.replace(fine=False), base.replace(top_k=3), base.replace(fine_places=2),
               base.replace(refine_steps=3), base.replace(n_candidates=32, candidate_yaws=2)]
    starts = _starts(tiny_site["truth"])
    items = [(goals[i % len(goals)], starts[i % len(starts)], options[i % len(options)]) for i in range(18)]
    batched = p.query_batch(items)
    assert len(batched) == len(items)
    for (g, s, cfg), got in zip(items, batched):
        _same(got, p.query(g, s, cfg))
    # Order within the batch does not matter either.
    for (g, s, cfg), got in zip(items[::-1], p.query_batch(items[::-1])):
        _same(got, p.query(g, s, cfg))


def test_a_failing_query_fails_only_itself(tiny_map, goals, tiny_site):
    p = tiny_map.planner
    starts = _starts(tiny_site["truth"])
    bad_start = starts[0].copy()
    bad_start[0] = np.nan
    items = [(goals[0], starts[0], None), (np.ones(7, np.float32), starts[1], None), (goals[1], bad_start, None),
             (goals[2], starts[2], None), (np.zeros(p.dim, np.float32), starts[0], None)]
    out = p.query_batch(items)
    assert isinstance(out[1], QueryError) and out[1].code == "WRONG_DIMENSION"
    assert isinstance(out[2], QueryError) and out[2].code == "BAD_POSE"
    assert isinstance(out[4], QueryError) and out[4].code == "BAD_GOAL"
    _same(out[0], p.query(*items[0]))
    _same(out[3], p.query(*items[3]))
    with pytest.raises(QueryError):
        p.query(*items[1])


def test_top_candidates_equal_the_full_sort(tiny_map):
    """Partial sorting picks the same candidates, in the same order, as the full stable sort."""
    p = tiny_map.planner

    def reference(sims, k):
        chosen = []
        for i in np.argsort(-sims, kind="stable"):
            if all(np.linalg.norm(p.node_pos[i] - p.node_pos[j]) >= p.config.candidate_separation_m for j in chosen):
                chosen.append(int(i))
            if len(chosen) >= k:
                break
        return chosen

    rng = np.random.default_rng(0)
    n = len(p.node_pos)
    for trial in range(30):
        sims = rng.normal(size=n).astype(np.float32)
        if trial % 3 == 0:
            sims = np.round(sims, 1)  # many ties
        if trial % 5 == 0:
            sims[:] = 0.5  # all tied: suppression walks far down the order
        for k in (1, 3, 5, 50):
            assert p.top_candidates(sims, k) == reference(sims, k)
