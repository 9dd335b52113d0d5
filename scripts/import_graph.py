"""The project's structure drawn from its own imports: modules, arrows, circles, floors.

Every import of a project module counts — module level, inside functions and under
``TYPE_CHECKING`` — because a function-local or type-only import hides a dependency without
removing it. Prints the number of files, arrows, import circles (strongly connected groups of more
than one module), floors (the longest chain of arrows once circles are merged), the arrows that
break the declared layers, and the imports made inside functions.

    python scripts/import_graph.py            # summary
    python scripts/import_graph.py --json     # everything, for tests and notes
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("lamp_core", "app", "web", "lamp_client")

# Layers, lowest first: an arrow may only point to the same layer or a lower one.
TOOLS = ("lamp_core.sim", "lamp_core.bench", "lamp_core.importers", "lamp_core.evaluate")
"""The simulator, the benchmark and evaluation against its ground truth, and the importers: above the method."""


def _under(m: str, prefixes: tuple[str, ...]) -> bool:
    return any(m == p or m.startswith(p + ".") or m.startswith(p + "_") for p in prefixes)


LAYERS = [
    ("ros", lambda m: m == "lamp_core.ros"),
    ("method", lambda m: m.startswith("lamp_core") and not _under(m, TOOLS) and m != "lamp_core.cli"),
    ("tools", lambda m: _under(m, TOOLS)),
    ("cli", lambda m: m == "lamp_core.cli"),
    ("viewer", lambda m: m.startswith("web")),
    ("service", lambda m: m.startswith("app")),
    ("client", lambda m: m.startswith("lamp_client")),
]


def layer_of(mod: str) -> int:
    for i, (_, pred) in enumerate(LAYERS):
        if pred(mod):
            return i
    return len(LAYERS)


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            mods[module_name(f)] = f
    return mods


def resolve(name: str, mods: dict[str, Path]) -> str | None:
    """The project module an imported dotted name lives in (the longest known prefix)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in mods:
            return cand
    return None


def imports_of(mod: str, path: Path, mods: dict[str, Path]) -> list[tuple[str, bool]]:
    """``(target module, inside a function)`` for every project import of ``mod``."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    out: list[tuple[str, bool]] = []

    def visit(node: ast.AST, in_func: bool) -> None:
        for child in ast.iter_child_nodes(node):
            f = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    t = resolve(a.name, mods)
                    if t:
                        out.append((t, in_func))
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (child.level - 1)]
                    prefix = ".".join(base + ([child.module] if child.module else []))
                else:
                    prefix = child.module or ""
                for a in child.names:
                    t = resolve(f"{prefix}.{a.name}", mods) or resolve(prefix, mods)
                    if t:
                        out.append((t, in_func))
            visit(child, f)

    visit(tree, False)
    return [(t, f) for t, f in out if t != mod]


def graph() -> tuple[nx.DiGraph, dict]:
    mods = project_modules()
    g = nx.DiGraph()
    g.add_nodes_from(mods)
    local = []
    for m, p in mods.items():
        for t, in_func in imports_of(m, p, mods):
            g.add_edge(m, t)
            if in_func:
                local.append((m, t))
    return g, {"function_local_imports": local}


def report() -> dict:
    g, extra = graph()
    circles = [sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1]
    cond = nx.condensation(g)
    floors = (nx.dag_longest_path_length(cond) + 1) if len(cond) else 0
    upward = sorted((a, b) for a, b in g.edges if layer_of(b) > layer_of(a))
    pkg_init = {m for m in g if m in PACKAGES}
    files = [m for m in g if m not in pkg_init or (ROOT / m / "__init__.py").is_file()]
    return {"files": len(files), "arrows": g.number_of_edges(), "circles": circles, "floors": floors,
            "upward_arrows": upward, "function_local_imports": len(extra["function_local_imports"]),
            "function_local": sorted(set(extra["function_local_imports"]))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r = report()
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{r['files']} files, {r['arrows']} arrows, {r['floors']} floors, {len(r['circles'])} import circles, "
          f"{len(r['upward_arrows'])} arrows up the layers, {r['function_local_imports']} project imports "
          f"inside functions")
    for c in r["circles"]:
        print("  circle:", " <-> ".join(c))
    for a, b in r["upward_arrows"]:
        print(f"  up: {a} -> {b}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
