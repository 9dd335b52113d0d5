"""lamp-client as a distribution of its own: it imports without the service's dependencies and the
service does not import it (.ci/run installs it into a fresh venv: `pip install ./lamp_client`)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_imports_without_server_dependencies():
    code = ("import sys, lamp_client; bad = [m for m in ('fastapi', 'torch', 'numpy', 'lamp_core', 'app', "
            "'sqlalchemy', 'viser', 'uvicorn', 'rclpy') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.replace("'", '"')) == []


def test_the_service_does_not_import_the_client():
    bad = []
    for pkg in ("app", "lamp_core"):
        for f in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                        [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
                bad += [f"{f.relative_to(ROOT)}: {m}" for m in mods if m.split(".")[0] == "lamp_client"]
    assert not bad, bad
