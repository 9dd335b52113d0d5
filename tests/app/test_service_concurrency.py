"""Many parallel queries while the map is replaced: every query succeeds, each on a whole
map version (old or new), and new queries see the new version afterwards."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor


def test_parallel_queries_during_replacement(fresh_tiny_client, tiny_query, auth):
    c = fresh_tiny_client
    services = c.app.state.services
    bundle = services.settings.resolved_data_dir / "demo" / "tiny-seed0" / "bundles" / "L1"
    assert (bundle / "bundle.json").is_file()
    n_threads, per_thread = 8, 10
    results: list[tuple[int, int | None, str]] = []
    lock = threading.Lock()
    started = threading.Barrier(n_threads + 1)

    texts = ["a bench", tiny_query["goal"]["text"], "a parked car", "a tree"]

    def worker(i: int) -> None:
        started.wait()
        for j in range(per_thread):
            body = {**tiny_query, "goal": {"text": texts[(i + j) % len(texts)]},
                    "options": {"top_k": 3, "refine_steps": 5}}
            r = c.post("/v1/query", json=body)
            with lock:
                results.append((r.status_code, r.json().get("map_version"), r.text[:200]))

    with ThreadPoolExecutor(n_threads) as pool:
        futures = [pool.submit(worker, i) for i in range(n_threads)]
        started.wait()
        versions = []
        for _ in range(2):  # two replacements while queries run
            r = c.put("/v1/admin/maps/sim-tiny/L1", json={"path": str(bundle)}, headers=auth)
            assert r.status_code == 200, r.text
            versions.append(r.json()["version"])
        for f in futures:
            f.result()

    assert versions == [2, 3]
    assert len(results) == n_threads * per_thread
    bad = [x for x in results if x[0] != 200]
    assert not bad, bad[:3]
    seen = [v for _, v, _ in results]
    print("versions seen:", {v: seen.count(v) for v in set(seen)})
    assert set(seen) <= {1, 2, 3}
    after = c.post("/v1/query", json=tiny_query).json()
    assert after["map_version"] == 3
    assert services.registry.get("sim-tiny", "L1").version == 3
    metrics = c.get("/metrics").text
    assert f'lamp_queries_total{{outcome="ok"}} {float(n_threads * per_thread + 1)}' in metrics
