"""ros2/lamp_nav2 as a ROS 2 package, checked without ROS: package.xml against the format-3 rules
(REP 149), what setup.py/setup.cfg install (as colcon reads them: setup.py run to its config stage),
the parameters (node, config/params.yaml, launch file) agreeing, and the node's imports (every ROS
package it imports is a declared dependency; every lamp_client/logic name exists)."""

from __future__ import annotations

import ast
import configparser
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

import lamp_client
from lamp_nav2 import logic, params

PKG = Path(__file__).resolve().parents[2] / "ros2" / "lamp_nav2"
# REP 149: these come first, in this order (description, maintainer+, license+, then url*, author*).
HEAD = ["name", "version", "description", "maintainer", "license"]
DEPENDS = {"depend", "build_depend", "build_export_depend", "buildtool_depend", "buildtool_export_depend",
           "exec_depend", "test_depend", "doc_depend", "conflict", "replace", "group_depend", "member_of_group"}
PY_DEPS = {"httpx": "python3-httpx", "pydantic": "python3-pydantic"}


def test_package_xml_follows_format_3():
    root = ET.parse(PKG / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    tags = [c.tag for c in root]
    head = [t for t in tags if t in HEAD + ["url", "author"]]
    assert head[:3] == HEAD[:3] and "license" in head and head.index("license") > head.index("maintainer")
    assert tags[:len(head)] == head, "name..author come before the dependencies"
    assert all(t in set(HEAD) | {"url", "author", "export"} | DEPENDS for t in tags), tags
    assert tags.count("name") == tags.count("version") == tags.count("description") == 1 and tags.count("export") <= 1
    assert re.fullmatch(r"[a-z][a-z0-9_]*", root.findtext("name")) and root.findtext("name") == "lamp_nav2"
    assert re.fullmatch(r"\d+\.\d+\.\d+", root.findtext("version"))
    assert all(m.get("email") and m.text.strip() for m in root.findall("maintainer"))
    assert root.find("export/build_type").text == "ament_python"
    deps = [d.text for d in root if d.tag in DEPENDS]
    assert len(deps) == len(set(deps)), "a dependency is declared twice"


def _setup_dist(monkeypatch):
    from distutils.core import run_setup  # setuptools' distutils, as colcon runs setup.py

    monkeypatch.chdir(PKG)
    return run_setup("setup.py", stop_after="config")


def test_setup_installs_launch_config_resource_and_the_executable(monkeypatch):
    dist = _setup_dist(monkeypatch)
    files = {dest: set(srcs) for dest, srcs in dist.data_files}
    assert files["share/ament_index/resource_index/packages"] == {"resource/lamp_nav2"}
    assert (PKG / "resource" / "lamp_nav2").is_file()
    assert {"package.xml", "README.md"} <= files["share/lamp_nav2"]
    assert files["share/lamp_nav2/launch"] == {"launch/lamp_nav2.launch.py"}
    assert files["share/lamp_nav2/config"] == {"config/params.yaml"}
    assert dist.entry_points["console_scripts"] == ["lamp_nav2 = lamp_nav2.node:main"]
    assert dist.get_version() == ET.parse(PKG / "package.xml").getroot().findtext("version")
    cfg = configparser.ConfigParser()
    cfg.read(PKG / "setup.cfg")
    # ros2 run looks in lib/<package>: the scripts go there, not to bin/.
    assert cfg["develop"]["script_dir"] == cfg["install"]["install_scripts"] == "$base/lib/lamp_nav2"


def test_parameters_agree_between_node_params_yaml_and_launch():
    doc = yaml.safe_load((PKG / "config" / "params.yaml").read_text())
    assert list(doc) == ["/**"] and doc["/**"]["ros__parameters"] == params.DEFAULTS
    tree = ast.parse((PKG / "launch" / "lamp_nav2.launch.py").read_text())
    consts = {t.id: ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
              for t in n.targets if isinstance(t, ast.Name)}
    overrides = consts["OVERRIDES"]
    assert set(overrides) <= set(params.DEFAULTS)
    assert all(isinstance(params.DEFAULTS[n], str) for n in overrides), "launch arguments are strings"
    node = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "Node")
    kw = {k.arg: k.value for k in node.keywords}
    assert {k: ast.literal_eval(kw[k]) for k in ("package", "executable", "name")} == \
        {"package": "lamp_nav2", "executable": "lamp_nav2", "name": "lamp_nav2"}
    declared = {ast.literal_eval(c.args[0]) for c in ast.walk(tree) if isinstance(c, ast.Call)
                and getattr(c.func, "id", "") == "DeclareLaunchArgument" and c.args
                and isinstance(c.args[0], ast.Constant)}
    assert declared == {"params_file", "use_sim_time", "namespace"}  # + one per OVERRIDES name (a comprehension)


def _imports(path: Path):
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.Import):
            yield from ((a.name, None) for a in n.names)
        elif isinstance(n, ast.ImportFrom):
            yield from ((("." * n.level) + (n.module or ""), a.name) for a in n.names)


def test_node_imports_are_declared_and_exist():
    root = ET.parse(PKG / "package.xml").getroot()
    deps = {d.text for d in root if d.tag in DEPENDS}
    stdlib = {"json", "math", "queue", "time", "os", "concurrent", "dataclasses", "collections", "typing",
              "__future__", "glob"}
    for f in [*(PKG / "lamp_nav2").glob("*.py"), PKG / "launch" / "lamp_nav2.launch.py"]:
        for mod, name in _imports(f):
            top = mod.split(".")[0]
            if mod == "lamp_client":
                assert hasattr(lamp_client, name), (f.name, name)
            elif mod.startswith("."):
                assert hasattr({".logic": logic, ".params": params}[mod], name), (f.name, mod, name)
            elif top not in stdlib:
                assert PY_DEPS.get(top, top) in deps, (f.name, mod)
    assert "launch_testing" in deps and (PKG / "test" / "test_launch.py").is_file()
