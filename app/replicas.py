"""Replica processes on one machine: ``python -m app serve`` on loopback ports, all on one
database, each with its own data dir (what the multi-replica tests and
``benchmarks/bench_replicas.py`` run; see docs/scale-out.md for a real deployment).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http_json(method: str, url: str, body: Any = None, headers: dict[str, str] | None = None,
              timeout: float = 30.0) -> tuple[int, Any]:
    """``(status, parsed JSON body or text)`` of one request (stdlib only)."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            raw, status = resp.read(), resp.status
    except urllib.error.HTTPError as e:
        raw, status = e.read(), e.code
    try:
        return status, json.loads(raw or b"null")
    except json.JSONDecodeError:
        return status, raw.decode(errors="replace")


@dataclass
class Replica:
    """One ``lamp serve`` process."""

    name: str
    data_dir: Path
    database_url: str
    env: dict[str, str] = field(default_factory=dict)
    """Extra ``LAMP_*`` (or other) environment variables."""
    port: int = field(default_factory=free_port)
    proc: subprocess.Popen | None = None
    workers: int | None = 1
    """``LAMP_WORKERS`` (one process a replica); None: ``lamp serve``'s default (one per core)."""

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def log_path(self) -> Path:
        return self.data_dir.parent / f"{self.name}.log"

    def start(self) -> "Replica":
        self.data_dir.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in os.environ.items() if not k.startswith("LAMP_")}
        env.update({"LAMP_DATA_DIR": str(self.data_dir), "LAMP_DATABASE_URL": self.database_url,
                    "LAMP_VIEWER": "0", "LAMP_DEMO_PRESET": "none", "LAMP_TORCH_THREADS": "1",
                    "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"})
        if self.workers is not None:  # one process a replica unless asked (lamp serve's default is one per core)
            env["LAMP_WORKERS"] = str(self.workers)
        env.update(self.env)
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--host", "127.0.0.1",
                                      "--port", str(self.port)], cwd=ROOT, env=env, stdout=log,
                                     stderr=subprocess.STDOUT)
        log.close()
        return self

    def wait_ready(self, timeout: float = 300.0) -> float:
        """Seconds until ``/readyz`` said ready; raises if the process dies or times out."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.proc is None or self.proc.poll() is not None:
                raise RuntimeError(f"replica {self.name} exited before it was ready:\n{self.log_tail()}")
            try:
                if http_json("GET", f"{self.base}/readyz", timeout=5)[0] == 200:
                    return time.monotonic() - t0
            except (urllib.error.URLError, OSError):
                pass
            time.sleep(0.5)
        raise TimeoutError(f"replica {self.name} not ready after {timeout:.0f} s:\n{self.log_tail()}")

    def get(self, path: str, **kw) -> tuple[int, Any]:
        return http_json("GET", self.base + path, **kw)

    def post(self, path: str, body: Any, **kw) -> tuple[int, Any]:
        return http_json("POST", self.base + path, body, **kw)

    def put(self, path: str, body: Any, **kw) -> tuple[int, Any]:
        return http_json("PUT", self.base + path, body, **kw)

    def kill(self) -> None:
        """SIGKILL: no clean-up of any kind (a crash)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(30)

    def stop(self, timeout: float = 20.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()

    def log_tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no log)"
