"""Torch threads are chosen on purpose: flag > LAMP_TORCH_THREADS > the role's default."""

from __future__ import annotations

import json
import threading

import pytest
import torch

from lamp_core import threads
from lamp_core.errors import ConfigError


@pytest.fixture
def restore_threads():
    from threadpoolctl import threadpool_info, threadpool_limits

    before = torch.get_num_threads()
    blas = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
    yield
    torch.set_num_threads(before)
    if blas:
        threadpool_limits(limits=blas[0], user_api="blas")


def test_precedence_flag_env_default(monkeypatch):
    monkeypatch.setattr(threads, "available_cores", lambda: 6)
    assert threads.choose_threads("build", env={}).threads == 6  # build: every core it may use
    assert threads.choose_threads("build", env={}).source == "default"
    assert threads.choose_threads("serve", env={}).threads == threads.SERVE_MAX_THREADS  # bounded
    env = {"LAMP_TORCH_THREADS": "3"}
    assert (threads.choose_threads("build", env=env).threads, threads.choose_threads("build", env=env).source) \
        == (3, "env")
    c = threads.choose_threads("build", flag=1, env=env)
    assert (c.threads, c.source, c.available_cores) == (1, "flag", 6)


def test_default_is_the_affinity_not_the_machine():
    import os

    assert threads.available_cores() == len(os.sched_getaffinity(0))


@pytest.mark.parametrize("bad", ["two", "-1", "5000"])
def test_bad_values_name_the_variable(bad):
    with pytest.raises(ConfigError, match="LAMP_TORCH_THREADS"):
        threads.choose_threads("build", env={"LAMP_TORCH_THREADS": bad})


def test_applied_to_torch_and_logged(restore_threads, caplog):
    target = 1 if torch.get_num_threads() != 1 else 2
    with caplog.at_level("INFO", logger="lamp_core.threads"):
        c = threads.set_threads("eval", flag=target)
    assert torch.get_num_threads() == target and c.threads == target
    out = []
    t = threading.Thread(target=lambda: out.append(torch.get_num_threads()))
    t.start()
    t.join()
    assert out == [target]  # new worker threads get it too
    assert f"torch intra-op threads: {target}, numpy's BLAS: {target}, for eval (flag" in caplog.text
    from threadpoolctl import threadpool_info

    assert all(p["num_threads"] == target for p in threadpool_info() if p["user_api"] == "blas")
    threads.set_threads("serve", flag=2)  # the service keeps numpy's memory-bound products on one thread
    assert torch.get_num_threads() == 2
    assert all(p["num_threads"] == 1 for p in threadpool_info() if p["user_api"] == "blas")


def test_zero_leaves_torch_alone(restore_threads):
    torch.set_num_threads(1)
    c = threads.set_threads("build", flag=0)
    assert (c.threads, c.source) == (1, "torch-default") and torch.get_num_threads() == 1


def test_cli_build_applies_and_reports_threads(tiny_site, tmp_path, capsys, restore_threads, monkeypatch):
    from lamp_core.cli import main

    monkeypatch.setenv("LAMP_TORCH_THREADS", "2")
    assert main(["build", str(tiny_site["capture"]), "--out", str(tmp_path / "b"), "--quiet", "--threads", "1",
                 "--nodes", "40"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["torch_threads"]["threads"] == 1 and rep["torch_threads"]["source"] == "flag"
    assert torch.get_num_threads() == 1
    assert rep["parts"]["field.safetensors"]["bytes"] > 0 and "explicit.npy" not in rep["parts"]
