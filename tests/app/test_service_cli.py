"""``python -m app serve`` starts a real uvicorn server on 127.0.0.1 (bounded in time)."""

from __future__ import annotations

import argparse
import subprocess

import httpx
from serving import free_port, serve, stop, wait_ready


def test_serve_subparser_registers():
    from app.cli import add_serve_subparser, run_serve

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    add_serve_subparser(sub)
    args = p.parse_args(["serve", "--host", "127.0.0.1", "--port", "8123", "--no-viewer", "--demo-preset", "none"])
    assert args.func is run_serve and args.port == 8123 and args.no_viewer


def test_python_m_app_serve(tmp_path):
    port = free_port()
    proc = serve(port, tmp_path, data_dir=tmp_path / "data", demo_preset="none", viewer="0", stdout=subprocess.PIPE)
    try:
        wait_ready(proc, port, timeout=60)
        r = httpx.post(f"http://127.0.0.1:{port}/v1/query", json={"site_id": "x"}, timeout=5)
        assert r.status_code == 400 and r.headers["content-type"] == "application/problem+json"
        assert (tmp_path / "data" / "lamp.db").is_file()
    finally:
        stop(proc)
    assert proc.returncode is not None
