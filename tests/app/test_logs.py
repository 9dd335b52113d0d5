"""Logs (issue 26): LAMP_LOG_FORMAT=json|text, one format for the service's and uvicorn's loggers,
an access line per request at info with request id, client id, site, level, status and duration,
the path but never the body."""

from __future__ import annotations

import io
import json
import logging

import pytest

from app.logs import RequestIdFilter, make_formatter
from app.replicas import Replica
from app.settings import SettingsError, load_settings


@pytest.fixture
def json_lines():
    """Records of the root logger as parsed JSON lines (the service's own handler setup)."""
    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    handler.setFormatter(make_formatter("json"))
    handler.addFilter(RequestIdFilter())
    root = logging.getLogger()
    old_level, access = root.level, logging.getLogger("lamp.access")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    access.setLevel(logging.INFO)
    try:
        yield lambda: [json.loads(line) for line in buf.getvalue().splitlines() if line.strip()]
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        access.setLevel(logging.NOTSET)


def test_query_access_line_in_json(tiny_client, tiny_query, json_lines):
    body = {**tiny_query, "client_id": "amr-07", "goal": {"text": "a secret goal text"}}
    r = tiny_client.post("/v1/query", json=body, headers={"X-Request-ID": "req-log-1"})
    assert r.status_code == 200, r.text
    tiny_client.get("/livez")
    lines = json_lines()
    access = [d for d in lines if d["logger"] == "lamp.access"]
    assert len(access) == 1, access  # /livez is logged at debug only
    a = access[0]
    assert a["level"] == "INFO" and a["request_id"] == "req-log-1"
    assert (a["method"], a["path"], a["status"]) == ("POST", "/v1/query", 200)
    assert a["duration_ms"] > 0 and a["time"]
    assert (a["site"], a["level_name"], a["client_id"]) == (tiny_query["site_id"],
                                                           tiny_query["start"]["level_name"], "amr-07")
    assert all("secret" not in json.dumps(d) for d in lines)  # no query body in any line
    own = [d for d in lines if d["logger"] == "lamp.engine"]  # the query's own line
    assert own and all(d["request_id"] == "req-log-1" and d.get("site") == tiny_query["site_id"] for d in own)


def test_text_format_and_setting():
    rec = logging.LogRecord("lamp.access", logging.INFO, __file__, 1, "GET %s", ("/v1/sites",), None)
    RequestIdFilter().filter(rec)
    assert make_formatter("text").format(rec).endswith(" INFO lamp.access [-]: GET /v1/sites")
    assert load_settings(log_format="JSON").log_format == "json"
    with pytest.raises(SettingsError):
        load_settings(log_format="xml")


@pytest.mark.slow
def test_uvicorn_and_service_share_the_json_format(tmp_path):
    rep = Replica("logs", tmp_path / "data", f"sqlite:///{tmp_path}/lamp.db", env={"LAMP_LOG_FORMAT": "json"})
    try:
        rep.start().wait_ready(120)
        assert rep.get("/v1/sites")[0] == 200
    finally:
        rep.stop()
    lines = [line for line in rep.log_path.read_text().splitlines() if line.strip()]
    records = [json.loads(line) for line in lines]  # every line is JSON (raises otherwise)
    loggers = {d["logger"] for d in records}
    assert "uvicorn.error" in loggers and "lamp.access" in loggers, loggers
    assert any(d["logger"] == "lamp.access" and d["path"] == "/v1/sites" and d["status"] == 200 for d in records)
