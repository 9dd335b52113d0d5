"""``lamp serve`` picks its worker count when none is given (issue 24): one per core up to
``MAX_DEFAULT_WORKERS``, fewer when memory is short, one on an accelerator; a given count wins;
the workers are forked after the supervisor pre-loaded the heavy modules."""

from __future__ import annotations

import argparse
import sys

import pytest

from app import workers
from app.cli import add_serve_subparser


def test_the_rule():
    big = 64 * 1024.0
    assert workers.default_workers(2, big)[0] == 2  # the 2-core machine scales without a flag
    assert workers.default_workers(1, big)[0] == 1
    assert workers.default_workers(16, big)[0] == workers.MAX_DEFAULT_WORKERS
    assert workers.default_workers(8, big, device="cuda:0")[0] == 1
    assert workers.default_workers(8, None)[0] == 4  # memory unknown: the cores decide
    per = workers.WORKER_MB + workers.DEFAULT_MAPS_MB
    n, why = workers.default_workers(8, 3 * per / workers.MEMORY_SHARE)
    assert n == 3 and "MiB available" in why  # half the memory holds three workers
    assert workers.default_workers(8, 10.0)[0] == 1  # never below one
    # the map budget is part of a worker's memory
    n_budget, _ = workers.default_workers(8, 3 * per / workers.MEMORY_SHARE, map_memory_mb=4096)
    assert n_budget == 1


def _run(monkeypatch, argv, cores=2, memory=64 * 1024.0):
    """``lamp serve`` with uvicorn stubbed: returns the worker count it ran with."""
    import uvicorn

    seen = {}
    monkeypatch.setattr("lamp_core.threads.available_cores", lambda: cores)
    monkeypatch.setattr(workers, "available_memory_mb", lambda: memory)
    monkeypatch.setattr(workers, "preload", lambda viewer=False: [])
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(app=app, **kw))
    monkeypatch.setattr("app.metrics.prepare_multiprocess_dir", lambda: "/tmp/unused")
    monkeypatch.setattr("app.workers.export_overrides", lambda o: seen.update(exported=dict(o)))
    p = argparse.ArgumentParser()
    add_serve_subparser(p.add_subparsers(dest="command"))
    args = p.parse_args(["serve", "--no-viewer", "--demo-preset", "none", *argv])
    assert args.func(args) == 0
    return seen


def test_serve_uses_the_rule_unless_a_count_is_given(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    seen = _run(monkeypatch, [])
    assert seen["workers"] == 2 and seen["app"] == "app.workers:create_worker_app"
    assert seen["exported"]["workers"] == 2  # the workers read it from LAMP_WORKERS
    seen = _run(monkeypatch, [], cores=1)
    assert seen["workers"] == 1 and not isinstance(seen["app"], str)  # one process: the app itself
    seen = _run(monkeypatch, ["--workers", "3"])
    assert seen["workers"] == 3
    monkeypatch.setenv("LAMP_WORKERS", "1")
    assert _run(monkeypatch, [])["workers"] == 1  # LAMP_WORKERS too


@pytest.mark.skipif(sys.platform != "linux", reason="fork start method")
def test_workers_are_forked_after_preloading(monkeypatch):
    import uvicorn
    import uvicorn._subprocess as sub

    loaded = []
    monkeypatch.setattr(workers, "preload", lambda viewer=False: loaded.append(viewer) or [])
    monkeypatch.setattr(uvicorn, "run", lambda *a, **k: None)
    monkeypatch.setattr(sub, "spawn", sub.spawn)  # restored after the test
    from app.settings import load_settings

    workers.serve_workers(load_settings(workers=2, viewer=True), {})
    assert loaded == [True] and sub.spawn.get_start_method() == "fork"


def test_preload_imports_the_heavy_modules():
    assert workers.preload(False) in ([], ["uvloop"], ["httptools"], ["uvloop", "httptools"])
    assert "torch" in sys.modules and "lamp_core.minilm" in sys.modules
