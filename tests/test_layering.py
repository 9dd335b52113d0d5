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


def _import_report():
    import importlib.util
    import sys

    path = Path(__file__).resolve().parents[1] / "scripts" / "import_graph.py"
    spec = importlib.util.spec_from_file_location("import_graph", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["import_graph"] = mod
    spec.loader.exec_module(mod)
    return mod.report()


def test_no_import_circles_and_no_arrow_up_the_layers():
    """Drawn from every import (module level, inside functions, type-only): no circle, and no arrow
    from a lower layer to a higher one (ros < the method < sim/bench/evaluate/importers < cli <
    web < app < lamp_client; scripts/import_graph.py)."""
    r = _import_report()
    assert r["circles"] == [], r["circles"]
    assert r["upward_arrows"] == [], r["upward_arrows"]


def test_ros_shapes_import_no_project_module():
    tree = ast.parse((Path(__file__).resolve().parents[1] / "lamp_core" / "ros.py").read_text())
    mods = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    mods += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert all(m.split(".")[0] in {"__future__", "math", "time", "typing", "numpy"} for m in mods), mods
    assert not any(isinstance(n, ast.ImportFrom) and n.level for n in ast.walk(tree))


def test_one_query_runner():
    """One function answers queries: the site runner and the answer patcher are gone."""
    import lamp_core.query as q
    import lamp_core.site as s

    assert not hasattr(s, "run_site_query") and not hasattr(s, "site_answer")
    assert callable(q.run_query) and callable(s.Site.single)


def test_no_file_over_600_lines():
    root = Path(__file__).resolve().parents[1]
    long = {str(f.relative_to(root)): n for d in ("lamp_core", "app", "web") for f in (root / d).rglob("*.py")
            if (n := len(f.read_text().splitlines())) > 600}
    assert not long, long
