"""Schema fuzzing of every operation with schemathesis against a real server (issue 12).

The service runs under uvicorn on 127.0.0.1 with the tiny demo site and a **throwaway map**
(``fuzz-throwaway/L1``): every PUT and DELETE is pointed at it, so the fuzzer cannot remove
what the read operations need (a PUT names the throwaway bundle 3 times in 10, so the map
comes back after a DELETE); read operations get the demo's site and level ids 3 times in 4 so
they reach past the 404s. Admin operations run with a test key. The run has a fixed seed
and a time budget (``LAMP_FUZZ_SECONDS``, default 300 s) and fails on any 5xx, any response
that does not match its documented schema, content type or headers, and any status code the
spec does not document.

Slow: enabled with ``LAMP_FUZZ=1`` (``.ci/run`` sets it), skipped in the quick suite.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

pytestmark = [pytest.mark.fuzz, pytest.mark.skipif(os.environ.get("LAMP_FUZZ") != "1",
                                                    reason="schema fuzzing runs with LAMP_FUZZ=1 (.ci/run)")]

SEED = 12
SECONDS = int(os.environ.get("LAMP_FUZZ_SECONDS", "300"))
EXAMPLES = int(os.environ.get("LAMP_FUZZ_EXAMPLES", "20"))
"""Read at import: the suite's autouse fixture clears LAMP_* variables before each test."""
MIN_CASES = 1000
CHECKS = ("not_a_server_error", "status_code_conformance", "content_type_conformance",
          "response_headers_conformance", "response_schema_conformance")
THROWAWAY = ("fuzz-throwaway", "L1")

CONFIG = """
[dictionaries.sites]
values = ["{site}"]
[dictionaries.levels]
values = ["{level}"]
[dictionaries.bundles]
values = ["{throwaway_bundle}"]

[[operations]]
include-method-regex = "^(GET|POST)$"
parameters = {{ "path.site_id" = {{ dictionary = "sites", probability = 0.75 }}, "path.level_name" = {{ dictionary = "levels", probability = 0.75 }}, "body.site_id" = {{ dictionary = "sites", probability = 0.75 }} }}

[[operations]]
include-method-regex = "^(PUT|DELETE)$"
parameters = {{ "path.site_id" = "{throwaway_site}", "path.level_name" = "{throwaway_level}", "body.path" = {{ dictionary = "bundles", probability = 0.3 }} }}
"""


def test_schema_fuzzing(tiny_cache, tiny_bundle, clone, tmp_path, admin_key, auth):
    from serving import free_port, serve, stop, wait_ready
    from tests.app.conftest import seed_data_dir

    seconds, examples = SECONDS, EXAMPLES
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or shutil.which("st")
    assert st, "schemathesis is not installed (pip install -e '.[test]')"
    data = seed_data_dir(tiny_cache, tmp_path / "data")
    clone(tiny_bundle, data / "fuzz-bundle", meta={"site": THROWAWAY[0], "level": THROWAWAY[1]})
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "server.log", "wb")
    proc = serve(port, tmp_path, log_level="info", stdout=log, data_dir=data, demo_preset="tiny", viewer="0",
                 admin_keys=admin_key, torch_threads=1)
    try:
        wait_ready(proc, port)
        r = httpx.post(f"{base}/v1/admin/maps", json={"path": "fuzz-bundle"}, headers=auth, timeout=60)
        assert r.status_code == 201, r.text
        cfg = tmp_path / "schemathesis.toml"
        cfg.write_text(CONFIG.format(site="sim-tiny", level="L1", throwaway_site=THROWAWAY[0],
                                     throwaway_level=THROWAWAY[1], throwaway_bundle="fuzz-bundle"))
        report = tmp_path / "report.json"
        cmd = [st, "--config-file", str(cfg), "run", f"{base}/openapi.json", "-H", f"Authorization: Bearer {admin_key}",
               "--checks", ",".join(CHECKS), "--max-examples", str(examples), "--seed", str(SEED),
               "--max-time", str(seconds), "--request-timeout", "60", "--workers", "1", "--no-color",
               "--report", "json", "--report-json-path", str(report)]
        run = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=seconds + 600,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert report.is_file(), run.stdout[-4000:] + run.stderr[-2000:]
        res = json.loads(report.read_text())
        cases = res["test_cases"]["generated"]
        ops = res["operations"]
        failures = {f["code"] + " " + f["title"]: f["operations"] for f in res["failures"]}
        print(f"\nschema fuzzing: {cases} cases over {ops['tested']}/{ops['total']} operations "
              f"(seed {SEED}, {res['running_time']:.0f} s, checks {','.join(CHECKS)}): "
              f"{'PASSED' if not failures and not res['errors'] else 'FAILED'}; "
              f"{res['test_cases']['unique_failures']} unique failures, {len(res['errors'])} errors")
        for what, where in failures.items():
            print(f"  {what}: {', '.join(where)}")
        assert not failures and not res["errors"], run.stdout[-12000:]
        assert ops["tested"] == ops["total"] >= 18 and ops["errored"] == 0
        assert cases >= MIN_CASES, f"only {cases} cases in {seconds} s"
        # The fuzzer could only touch the throwaway map: the demo site still answers.
        site = httpx.get(f"{base}/v1/sites/sim-tiny", timeout=30).json()
        assert site["levels"][0]["loaded"] and site["levels"][0]["bundle_version"] == 1
    finally:
        stop(proc)
        log.close()
    server_log = (tmp_path / "server.log").read_text(errors="replace")
    assert "unhandled error" not in server_log, server_log[server_log.find("unhandled error") - 200:][:4000]
