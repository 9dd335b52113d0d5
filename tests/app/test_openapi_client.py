"""A client generated from the served OpenAPI document works (issue 28).

``openapi-python-client`` (0.29.1) generates a client from a real server's ``/openapi.json``
into a temporary directory with no warning and one function per operation; ``pip install
--target`` installs it (no network: its dependencies httpx and attrs are the service's); the
test then drives the loopback server (tiny demo site) with the generated models: ``POST
/v1/query`` (the answer fields the README names, and the parsed model round-trips the whole
answer), ``GET /v1/sites``, a heatmap, and the admin uploads as multipart ``file`` parts and a raw
``application/octet-stream`` body.

About 40 s on 2 cores; runs with ``LAMP_GENCLIENT=1`` (``.ci/run``), skipped in the quick suite.
"""

from __future__ import annotations

import importlib
import io
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import yaml

pytestmark = [pytest.mark.genclient, pytest.mark.skipif(
    os.environ.get("LAMP_GENCLIENT") != "1", reason="the generated-client test runs with LAMP_GENCLIENT=1 (.ci/run)")]

GENERATOR = "openapi-python-client"
CONFIG = "project_name_override: lamp-api-client\npackage_name_override: lamp_api_client\npost_hooks: []\n"
PACKAGE = "lamp_api_client"


def _generate(spec: dict, tmp: Path) -> tuple[Path, str]:
    """Generate and install the client; returns (install dir, generator output)."""
    exe = shutil.which(GENERATOR, path=str(Path(sys.executable).parent)) or shutil.which(GENERATOR)
    assert exe, f"{GENERATOR} is not installed (pip install {GENERATOR}==0.29.1)"
    (tmp / "openapi.json").write_text(json.dumps(spec))
    (tmp / "config.yaml").write_text(CONFIG)
    gen = subprocess.run([exe, "generate", "--path", str(tmp / "openapi.json"), "--output-path", str(tmp / "gen"),
                          "--config", str(tmp / "config.yaml"), "--meta", "setup"],
                         capture_output=True, text=True, timeout=300)
    out = gen.stdout + gen.stderr
    assert gen.returncode == 0, out
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                          "--no-index", "--target", str(tmp / "site"), str(tmp / "gen")],
                         capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stdout + pip.stderr
    return tmp / "site", out


def test_generated_client_drives_the_service(tiny_cache, tiny_demo, tiny_bundle, clone, tmp_path, admin_key):
    from serving import free_port, serve, stop, wait_ready
    from tests.app.conftest import seed_data_dir

    from app.store import bundle_archive_bytes

    data = seed_data_dir(tiny_cache, tmp_path / "data")
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = serve(port, tmp_path, data_dir=data, demo_preset="tiny", viewer="0", admin_keys=admin_key,
                 torch_threads=1)
    try:
        wait_ready(proc, port)
        spec = httpx.get(f"{base}/openapi.json", timeout=30).json()
        site_dir, out = _generate(spec, tmp_path)
        # No warning: every operation and every schema became code.
        assert "warning" not in out.lower() and "unable" not in out.lower(), out
        sys.path.insert(0, str(site_dir))
        try:
            _drive(base, spec, site_dir, tiny_demo.example, admin_key,
                   bundle_archive_bytes(clone(tiny_bundle, tmp_path / "up", meta={"site": "genclient"}), "tar.gz"))
        finally:
            sys.path.remove(str(site_dir))
            for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
                del sys.modules[name]
    finally:
        stop(proc)


def _drive(base: str, spec: dict, site_dir: Path, example: dict, admin_key: str, archive: bytes) -> None:
    pkg = importlib.import_module(PACKAGE)
    assert Path(pkg.__file__).is_relative_to(site_dir)
    from lamp_api_client.api.admin import import_map, put_site_file, replace_map
    from lamp_api_client.api.query import query
    from lamp_api_client.api.sites import get_heatmap, list_sites
    from lamp_api_client.models import (HeatmapPublic, MapPublic, MapUpload, QueryOptions, QueryRequest,
                                        QueryResponse, SiteFileUpload, SitesPublic, Start, TextGoal)
    from lamp_api_client.types import File

    ops = {op["operationId"] for item in spec["paths"].values() for op in item.values()}
    generated = {p.stem for p in (site_dir / PACKAGE / "api").rglob("*.py") if p.stem != "__init__"}
    assert ops == generated, ops ^ generated

    client = pkg.Client(base_url=base, timeout=httpx.Timeout(60))
    admin = pkg.AuthenticatedClient(base_url=base, token=admin_key, timeout=httpx.Timeout(120))

    # POST /v1/query with the typed request models.
    body = QueryRequest(site_id=example["site_id"], goal=TextGoal(text=example["goal"]["text"]),
                        start=Start.from_dict(example["start"]), options=QueryOptions(top_k=3))
    r = query.sync_detailed(client=client, body=body)
    assert r.status_code == 200, r.content[:2000]
    a = r.parsed
    assert isinstance(a, QueryResponse)
    assert a.to_dict() == json.loads(r.content)  # the generated model holds the whole answer
    assert isinstance(a.found, bool) and (a.confidence is None or 0 <= a.confidence <= 1)
    goal = a.goal.pose.position
    assert all(math.isfinite(v) for v in (goal.x, goal.y, goal.z)) and a.goal.level_name == example["start"][
        "level_name"]
    assert a.nav_path.poses and a.nav_path.poses[-1].pose.to_dict() == a.goal.pose.to_dict()
    assert a.coarse_path.waypoints and a.coarse_path.length_m >= 0
    assert a.fine_path.poses and a.fine_path.poses[-1].pose.to_dict() == a.goal.pose.to_dict()

    # A bad goal is a typed problem (the service's code, not a client-side failure).
    bad = query.sync_detailed(client=client, body=QueryRequest.from_dict({**body.to_dict(), "goal": {"text": " "}}))
    assert bad.status_code == 422 and bad.parsed.code == "EMPTY_TEXT"

    # GET /v1/sites and a heatmap.
    sites = list_sites.sync(client=client)
    assert isinstance(sites, SitesPublic) and sites.count >= 1
    site = next(s for s in sites.data if s.site_id == example["site_id"])
    level = site.levels[0]
    assert level.loaded and level.node_count > 0
    hm = get_heatmap.sync(site_id=site.site_id, level_name=level.level_name, client=client,
                          text=example["goal"]["text"])
    assert isinstance(hm, HeatmapPublic) and len(hm.sims) == len(hm.ys) and len(hm.sims[0]) == len(hm.xs)
    assert hm.min_ <= hm.max_  # the generator renames fields named like builtins

    # Admin uploads: a map as a multipart file part, then as a raw octet-stream body; a site file.
    m = import_map.sync_detailed(client=admin, body=MapUpload(file=File(payload=io.BytesIO(archive),
                                                                        file_name="b.tar.gz")))
    assert m.status_code == 201, m.content[:2000]
    assert isinstance(m.parsed, MapPublic) and m.parsed.site_id == "genclient" and m.parsed.version == 1
    m2 = replace_map.sync_detailed(site_id="genclient", level_name=m.parsed.level_name, client=admin,
                                   body=File(payload=io.BytesIO(archive)))
    assert m2.status_code == 200 and m2.parsed.version == 2, m2.content[:2000]
    doc = {"format": "lamp-site/1", "site": site.site_id,
           "levels": {level.level_name: {"elevation": level.elevation_m, "bundle": level.level_name}}}
    sf = put_site_file.sync_detailed(site_id=site.site_id, client=admin, body=SiteFileUpload(
        file=File(payload=io.BytesIO(yaml.safe_dump(doc).encode()), file_name="site.yaml")))
    assert sf.status_code == 200 and json.loads(sf.content)["site_version"] == 1, sf.content[:2000]
