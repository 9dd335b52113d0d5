"""The core must know nothing of HTTP, databases or the viewer."""

import ast
from pathlib import Path

FORBIDDEN = {"fastapi", "starlette", "sqlalchemy", "alembic", "viser", "app", "web", "uvicorn"}


def test_lamp_core_imports_no_upper_layer():
    root = Path(__file__).resolve().parents[1] / "lamp_core"
    bad = []
    for f in root.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            bad += [f"{f.name}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert not bad, bad


def test_web_does_not_import_app_internals():
    root = Path(__file__).resolve().parents[1] / "web"
    bad = []
    for f in root.rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and \
                    node.module.split(".")[0] == "app":
                bad.append(f"{f.name}: {node.module}")
            if isinstance(node, ast.Import):
                bad += [f"{f.name}: {a.name}" for a in node.names if a.name.split(".")[0] == "app"]
    assert not bad, bad
