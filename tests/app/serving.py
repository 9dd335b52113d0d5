"""Real ``python -m app serve`` processes for tests (127.0.0.1, bounded in time)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(port: int, cwd: Path, *, log_level: str = "warning", stdout=subprocess.DEVNULL,
          **lamp_env: str) -> subprocess.Popen:
    """Start the service on ``127.0.0.1:port`` with ``LAMP_<KEY>=value`` for each keyword (and
    none of the caller's LAMP_* variables). One worker process unless ``workers`` is given (the
    default count of ``lamp serve`` is tested in test_workers_default.py)."""
    if not any(k.lower() == "workers" for k in lamp_env):
        lamp_env["workers"] = "1"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
    env.update({f"LAMP_{k.upper()}": str(v) for k, v in lamp_env.items()})
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port),
                             "--log-level", log_level], cwd=cwd, env=env, stdout=stdout,
                            stderr=subprocess.DEVNULL if stdout is subprocess.DEVNULL else subprocess.STDOUT)


def wait_ready(proc: subprocess.Popen, port: int, timeout: float = 120) -> httpx.Response:
    """Poll ``/readyz`` until 200 (or fail with the server's output if it exits)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            out = proc.stdout.read().decode() if proc.stdout else ""
            raise AssertionError(f"the server exited ({proc.returncode}): {out[-2000:]}")
        try:
            r = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2)
            if r.status_code == 200:
                return r
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    raise AssertionError(f"not ready after {timeout} s")


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 15 s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
