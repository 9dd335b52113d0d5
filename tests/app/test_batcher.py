"""The query batcher: same answers as unbatched queries, bounded holding, isolated failures."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from app.batcher import QueryBatcher
from lamp_core.errors import QueryError
from lamp_core.geometry import camera_quat_from_yaw


@pytest.fixture(scope="module")
def tiny_map(tiny_site):
    from lamp_core.bundle import load_bundle

    return load_bundle(tiny_site["bundle"], evaluation=False)


@pytest.fixture(scope="module")
def goals(tiny_map, tiny_site):
    from lamp_core.encoders import get_encoder

    texts = [q for o in tiny_site["truth"]["objects"] for q in o["queries"][:1]]
    return np.asarray(get_encoder(tiny_map.encoder_id).embed_text(texts), dtype=np.float32)


SLACK_S = 0.25
"""Scheduling slack (s) on top of a wait: a loaded 2-core CI machine delays threads that much."""


def _starts(truth):
    return [np.concatenate([s[:3], camera_quat_from_yaw(s[3])]) for s in truth["starts"]]


def test_concurrent_queries_through_the_batcher_equal_direct_queries(tiny_map, goals, tiny_site):
    b = QueryBatcher(max_batch=8, max_wait_ms=20)
    starts = _starts(tiny_site["truth"])
    opts = [{}, {"top_k": 3}, {"fine": False}, {"fine_places": 2}, {"n_candidates": 24}]
    jobs = [(goals[i % len(goals)], starts[i % len(starts)], opts[i % len(opts)]) for i in range(20)]
    futures = [b.submit(tiny_map, g, s, **o) for g, s, o in jobs]
    got = [f.result(60) for f in futures]
    b.stop()
    assert b.stats()["batches"] < len(jobs)  # they really were batched
    for (g, s, o), res in zip(jobs, got):
        ref = tiny_map.query(g, s, **o)
        assert res.goal_node == ref.goal_node and res.coarse_nodes == ref.coarse_nodes
        assert [c.node for c in res.candidates] == [c.node for c in ref.candidates]
        np.testing.assert_allclose(res.goal_pose, ref.goal_pose, atol=1e-5)
        assert res.confidence == pytest.approx(ref.confidence, abs=1e-5)


class _Recorder:
    """A stand-in map that records when each batch was dispatched and answers instantly."""

    def __init__(self, fail_on=None, busy_s: float = 0.0):
        self.dispatched: list[tuple[float, int]] = []
        self.fail_on = fail_on
        self.busy_s = busy_s

    def query_batch(self, items):
        self.dispatched.append((time.monotonic(), len(items)))
        time.sleep(self.busy_s)
        return [QueryError("bad one", code="BAD_GOAL") if g == self.fail_on else ("ok", g) for g, _, _ in items]

    def query(self, g, s, **o):  # pragma: no cover - only on a failed batch call
        raise AssertionError("not used")


def test_a_lone_query_is_held_no_longer_than_the_wait():
    m = _Recorder()
    wait_ms = 80.0
    b = QueryBatcher(max_batch=16, max_wait_ms=wait_ms)
    for _ in range(3):
        t0 = time.monotonic()
        assert b.query(m, 1, None) == ("ok", 1)
        held = m.dispatched[-1][0] - t0
        assert held <= wait_ms / 1e3 + SLACK_S, held  # the wait, plus scheduling slack
    assert b.stats()["max_hold_ms"] <= wait_ms + 1e3 * SLACK_S
    b.stop()


def test_a_full_batch_goes_at_once():
    m = _Recorder()
    b = QueryBatcher(max_batch=4, max_wait_ms=5000)
    t0 = time.monotonic()
    fs = [b.submit(m, i, None) for i in range(4)]
    assert [f.result(10) for f in fs] == [("ok", i) for i in range(4)]
    assert time.monotonic() - t0 < 2.0 and m.dispatched[0][1] == 4  # not the 5 s wait
    b.stop()


def test_queries_queued_behind_a_busy_worker_are_not_held_again():
    m = _Recorder(busy_s=0.3)
    wait_ms = 100.0
    b = QueryBatcher(max_batch=64, max_wait_ms=wait_ms)
    first = b.submit(m, 0, None)
    time.sleep(0.15)  # the worker is busy with the first batch now
    rest = [b.submit(m, i, None) for i in range(1, 6)]
    for f in [first, *rest]:
        f.result(10)
    # Batch 2 went when the worker became free plus at most the wait (its queries arrived long before).
    (t1, n1), (t2, n2) = m.dispatched[:2]
    assert n1 == 1 and n2 == 5
    assert t2 - (t1 + 0.3) <= wait_ms / 1e3 + SLACK_S
    assert b.stats()["max_hold_ms"] <= wait_ms + 1e3 * SLACK_S
    b.stop()


def test_a_failing_query_fails_only_itself(tiny_map, goals, tiny_site):
    starts = _starts(tiny_site["truth"])
    b = QueryBatcher(max_batch=8, max_wait_ms=50)
    good = [b.submit(tiny_map, goals[i], starts[i]) for i in range(3)]
    bad_dim = b.submit(tiny_map, np.ones(5, np.float32), starts[0])
    bad_opt = b.submit(tiny_map, goals[0], starts[0], top_k=0)
    with pytest.raises(QueryError) as e:
        bad_dim.result(60)
    assert e.value.code == "WRONG_DIMENSION"
    with pytest.raises(Exception, match="top_k"):
        bad_opt.result(60)
    for i, f in enumerate(good):
        assert f.result(60).goal_node == tiny_map.query(goals[i], starts[i]).goal_node
    b.stop()
    # A stand-in map whose batch holds one failing query among good ones.
    m = _Recorder(fail_on=2)
    b = QueryBatcher(max_batch=8, max_wait_ms=50)
    fs = [b.submit(m, i, None) for i in range(4)]
    with pytest.raises(QueryError):
        fs[2].result(10)
    assert [fs[i].result(10) for i in (0, 1, 3)] == [("ok", 0), ("ok", 1), ("ok", 3)]
    b.stop()


def test_bad_settings_are_refused():
    for kw in ({"max_batch": 0}, {"max_wait_ms": -1}, {"workers": 0}):
        with pytest.raises(ValueError):
            QueryBatcher(**kw)


def test_many_threads_one_worker(tiny_map, goals, tiny_site):
    """64 request threads at once: every one answered, no errors, batches bounded."""
    starts = _starts(tiny_site["truth"])
    b = QueryBatcher(max_batch=16, max_wait_ms=5)
    out, errors = [], []

    def client(i):
        try:
            out.append(b.query(tiny_map, goals[i % len(goals)], starts[i % len(starts)]))
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(64)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    b.stop()
    assert not errors and len(out) == 64
    assert max(b.stats()["sizes"]) <= 16


def test_service_batches_concurrent_http_queries(served_app, tiny_cache, tmp_path, tiny_demo, tiny_site):
    """Through HTTP: concurrent queries are batched and answer as the same queries sent alone."""
    import copy
    from concurrent.futures import ThreadPoolExecutor

    c = served_app(tiny_cache, tmp_path / "data", batch_max_size=8, batch_wait_ms=30)
    try:
        texts = [o["queries"][0] for o in tiny_site["truth"]["objects"]]
        bodies = []
        for i, t in enumerate(texts):
            b = copy.deepcopy(tiny_demo.example)
            b["goal"] = {"text": t}
            b["options"] = {"detail": "full"}  # candidates are listed in full answers only
            if i % 3 == 1:
                b["options"] = {"top_k": 2, "detail": "full"}
            bodies.append(b)
        alone = [c.post("/v1/query", json=b).json() for b in bodies]
        with ThreadPoolExecutor(len(bodies)) as ex:
            together = list(ex.map(lambda b: c.post("/v1/query", json=b), bodies))
        assert all(r.status_code == 200 for r in together), [r.text for r in together if r.status_code != 200]
        for a, r in zip(alone, together):
            t = r.json()
            assert t["goal"]["node_id"] == a["goal"]["node_id"]
            assert [x["node_id"] for x in t["candidates"]] == [x["node_id"] for x in a["candidates"]]
            assert t["goal"]["pose"]["position"] == pytest.approx(a["goal"]["pose"]["position"], abs=1e-4)
        st = c.get("/healthz").json()["batcher"]
        assert st["queries"] >= 2 * len(bodies) and st["batches"] < st["queries"]
        bad = copy.deepcopy(tiny_demo.example)
        bad["goal"] = {"embedding": [1.0, 0.0]}
        with ThreadPoolExecutor(4) as ex:
            rs = list(ex.map(lambda b: c.post("/v1/query", json=b), [bodies[0], bad, bodies[1], bodies[2]]))
        assert [r.status_code for r in rs] == [200, 422, 200, 200]
    finally:
        c.__exit__(None, None, None)
