"""The lock files (issue 26): every dependency pyproject.toml names is pinned, with hashes, at one
version across the locks; the torch-less view the image installs drops only the torch stack."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
PIN = re.compile(r"(?m)^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)")


def pins(text: str) -> dict[str, str]:
    return {canonicalize_name(n): v for n, v in PIN.findall(text)}


def lock(name: str) -> str:
    return (ROOT / "requirements" / f"{name}.lock").read_text()


def declared(*extras: str) -> set[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"]) if not extras or "core" in extras else []
    for extra in extras:
        reqs += project["optional-dependencies"].get(extra, [])
    return {canonicalize_name(Requirement(r).name) for r in reqs}


def test_every_declared_dependency_is_pinned_with_hashes_at_one_version():
    test, serve = pins(lock("test")), pins(lock("serve"))
    assert declared("core", "serve", "import", "bench", "postgres", "test") - set(test) == set()
    assert declared("core", "serve", "postgres") - set(serve) == set()
    # Serving stays lean: no importer, plotting or test tool in the serve lock.
    assert (declared("import", "bench") | {"pytest", "ruff", "playwright", "schemathesis"}) & set(serve) == set()
    assert {n: v for n, v in serve.items() if test.get(n) != v} == {}
    assert test["torch"] == "2.14.1" and test["setuptools"]
    for name in ("test", "serve", "pip"):
        blocks = re.split(r"(?m)^(?=[A-Za-z0-9])", lock(name))[1:]
        assert blocks and all("--hash=sha256:" in b for b in blocks), name


def test_the_torchless_view_drops_only_the_torch_stack():
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "lock_without_torch.py"),
                          str(ROOT / "requirements" / "serve.lock")], capture_output=True, text=True, check=True).stdout
    full, rest = pins(lock("serve")), pins(out)
    dropped = set(full) - set(rest)
    assert {"torch", "torchvision", "triton"} <= dropped
    assert all(re.match(r"^(torch|torchvision|triton|nvidia-.*|cuda-.*)$", n) for n in dropped), dropped
    assert {"fastapi", "numpy", "sentence-transformers"} <= set(rest)
    assert "nvidia" not in out.lower().replace("# via", "")
