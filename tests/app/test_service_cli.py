"""``python -m app serve`` starts a real uvicorn server on 127.0.0.1 (bounded in time)."""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_subparser_registers():
    from app.cli import add_serve_subparser, run_serve

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    add_serve_subparser(sub)
    args = p.parse_args(["serve", "--host", "127.0.0.1", "--port", "8123", "--no-viewer", "--demo-preset", "none"])
    assert args.func is run_serve and args.port == 8123 and args.no_viewer


def test_python_m_app_serve(tmp_path):
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
    env.update(LAMP_DATA_DIR=str(tmp_path / "data"), LAMP_DEMO_PRESET="none", LAMP_VIEWER="0",
               PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port),
                             "--log-level", "warning"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        ready = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                ready = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2)
                if ready.status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        assert ready is not None and ready.status_code == 200, proc.stdout.read().decode() if proc.poll() else ""
        r = httpx.post(f"http://127.0.0.1:{port}/v1/query", json={"site_id": "x"}, timeout=5)
        assert r.status_code == 400 and r.headers["content-type"] == "application/problem+json"
        assert (tmp_path / "data" / "lamp.db").is_file()
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    assert proc.returncode is not None
