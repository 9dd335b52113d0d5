"""Prometheus metrics: HTTP RED metrics by route template and status, the process and build
collectors, query stages without a ``total`` stage, and prometheus-client's multiprocess mode
over two real worker processes (one scrape sums both)."""

from __future__ import annotations

import re
import time

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.app.serving import free_port, serve, stop, wait_ready

QUERY = {"site_id": "nowhere", "goal": {"text": "a bench"},
         "start": {"level_name": "L1", "position": {"x": 0, "y": 0, "z": 0}, "yaw": 0.0}}


def samples(text: str) -> list[tuple[str, dict[str, str], float]]:
    return [(s.name, s.labels, s.value) for fam in text_string_to_metric_families(text) for s in fam.samples]


def value(text: str, name: str, **labels: str) -> float:
    """Sum of the samples of ``name`` whose labels include ``labels``."""
    return sum(v for n, lab, v in samples(text) if n == name and labels.items() <= lab.items())


def test_http_metrics_by_route_template_and_status(empty_client):
    empty_client.get("/v1/sites/nowhere")
    empty_client.get("/v1/sites/elsewhere")
    empty_client.post("/v1/query", json=QUERY)
    empty_client.get("/no/such/path")
    empty_client.post("/v1/query", content=b"x" * (2 << 20), headers={"content-type": "application/json"})
    text = empty_client.get("/metrics").text
    # The template, never the client's site id; each status its own series.
    assert value(text, "http_requests_total", method="GET", route="/v1/sites/{site_id}", status="404") == 2
    assert value(text, "http_requests_total", route="/v1/query", status="404") == 1
    assert value(text, "http_requests_total", route="/v1/query", status="413") == 1  # BodyLimitMiddleware's own
    assert value(text, "http_requests_total", route="<unmatched>", status="404") == 1
    assert "nowhere" not in text and "elsewhere" not in text and "/no/such" not in text
    assert value(text, "http_request_duration_seconds_count", route="/v1/sites/{site_id}", status="404") == 2
    assert value(text, "http_request_duration_seconds_sum", route="/v1/sites/{site_id}") > 0
    families = {f.name: f for f in text_string_to_metric_families(text)}
    assert families["http_requests"].type == "counter"
    assert families["http_request_duration_seconds"].type == "histogram"
    assert {"method", "route", "status"} == set(families["http_requests"].samples[0].labels)


def test_process_platform_and_build_info(empty_client):
    text = empty_client.get("/metrics").text
    assert value(text, "process_resident_memory_bytes") > 10 << 20
    assert value(text, "process_cpu_seconds_total") > 0
    assert any(n == "python_info" for n, _, _ in samples(text))
    build = [lab for n, lab, v in samples(text) if n == "lamp_build_info" and v == 1]
    assert len(build) == 1 and set(build[0]) == {"version", "git_sha", "torch"}
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", build[0]["version"]) and build[0]["torch"].startswith("2.")
    assert build[0]["git_sha"] != ""


def test_stages_have_no_total_and_the_query_has_its_own_histogram():
    from app.metrics import Metrics

    m = Metrics()
    m.observe_stages({"text_embed": 1.0, "coarse": 2.0, "fine": 3.0, "total": 6.5})
    text = m.render()[0].decode()
    stages = {lab["stage"] for n, lab, _ in samples(text) if n == "lamp_query_stage_seconds_count"}
    assert stages == {"text_embed", "coarse", "fine"}
    assert value(text, "lamp_query_stage_seconds_sum") == pytest.approx(0.006)  # a sum over stages: no double count
    assert value(text, "lamp_query_seconds_sum") == pytest.approx(0.0065)
    assert value(text, "lamp_query_seconds_count") == 1


def test_prepare_multiprocess_dir_empties_a_given_dir(tmp_path, monkeypatch):
    from app.metrics import MULTIPROC_ENV, prepare_multiprocess_dir

    old = tmp_path / "counter_123.db"
    old.write_bytes(b"x")
    monkeypatch.setenv(MULTIPROC_ENV, str(tmp_path))
    assert prepare_multiprocess_dir() == str(tmp_path) and not old.exists()


@pytest.mark.slow
def test_one_scrape_sums_two_real_worker_processes(tmp_path):
    """``lamp serve --workers 2`` (no maps): requests spread over both workers (each its own
    connection) are all in one scrape, whichever worker answers it."""
    port = free_port()
    proc = serve(port, tmp_path, WORKERS="2", DEMO_PRESET="none", VIEWER="0", DATA_DIR=str(tmp_path / "data"))
    try:
        wait_ready(proc, port, timeout=240)
        base = f"http://127.0.0.1:{port}"
        pids: dict[int, int] = {}
        deadline = time.monotonic() + 120
        n = 0
        while time.monotonic() < deadline and (len(pids) < 2 or n < 20):
            h = httpx.get(f"{base}/healthz", timeout=30).json()  # a new connection each time
            pid = int(h["replica"].rsplit(":", 1)[1])
            pids[pid] = pids.get(pid, 0) + 1
            n += 1
        assert len(pids) == 2, f"only one worker answered: {pids}"
        for _ in range(3):  # every scrape, whichever worker answers it, sees both workers' counts
            text = httpx.get(f"{base}/metrics", timeout=30).text
            assert value(text, "http_requests_total", route="/healthz", status="200") == n
            rss = {lab["pid"] for name, lab, _ in samples(text) if name == "process_resident_memory_bytes"}
            assert rss == {str(p) for p in pids}
            assert value(text, "lamp_ready") == 1  # livemin over the live workers
            assert sum(1 for name, _, v in samples(text) if name == "lamp_build_info") == 1
    finally:
        stop(proc)
