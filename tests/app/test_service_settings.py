"""Service settings: defaults, LAMP_* environment, start-up errors naming the variable."""

from __future__ import annotations

import pytest

from app.settings import Settings, SettingsError, load_settings


def test_defaults(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    s = load_settings()
    assert s.host == "127.0.0.1" and s.port == 8000 and s.viewer_port == 8080
    assert s.demo_preset == "small" and s.device == "cpu" and s.viewer is True
    assert s.allow_random_weights is False
    assert s.resolved_data_dir == (tmp_path / "data").resolve()
    assert s.sqlalchemy_url == f"sqlite:///{(tmp_path / 'data' / 'lamp.db').resolve()}"
    assert s.admin_key_list == []


def test_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("LAMP_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.setenv("LAMP_PORT", "9001")
    monkeypatch.setenv("LAMP_ADMIN_KEYS", "aaaaaaaaaaaaaaaa, bbbbbbbbbbbbbbbbbb ")
    monkeypatch.setenv("LAMP_DEMO_PRESET", "TINY")
    monkeypatch.setenv("LAMP_ALLOW_RANDOM_WEIGHTS", "1")
    monkeypatch.setenv("LAMP_VIEWER", "0")
    monkeypatch.setenv("LAMP_DATABASE_URL", "postgresql+psycopg://u:p%40ss@db:5432/lamp")
    s = load_settings()
    assert s.port == 9001 and s.demo_preset == "tiny" and s.allow_random_weights and not s.viewer
    assert s.admin_key_list == ["aaaaaaaaaaaaaaaa", "bbbbbbbbbbbbbbbbbb"]
    assert s.sqlalchemy_url.startswith("postgresql+psycopg://")


@pytest.mark.parametrize("var,value,needle", [
    ("LAMP_PORT", "0", "LAMP_PORT"),
    ("LAMP_PORT", "http", "LAMP_PORT"),
    ("LAMP_DEMO_PRESET", "huge", "LAMP_DEMO_PRESET"),
    ("LAMP_DEVICE", "tpu", "LAMP_DEVICE"),
    ("LAMP_ADMIN_KEYS", "short", "LAMP_ADMIN_KEYS"),
    ("LAMP_MAX_TOP_K", "0", "LAMP_MAX_TOP_K"),
    ("LAMP_DATABASE_URL", "not a url", "LAMP_DATABASE_URL"),
    ("LAMP_LOG_LEVEL", "loud", "LAMP_LOG_LEVEL"),
])
def test_bad_values_name_the_variable(monkeypatch, var, value, needle):
    monkeypatch.setenv(var, value)
    with pytest.raises(SettingsError) as ei:
        load_settings()
    msg = str(ei.value)
    assert needle in msg
    if var in ("LAMP_ADMIN_KEYS", "LAMP_DATABASE_URL"):
        assert value not in msg, "secrets must not be echoed"
    else:
        assert repr(value) in msg or value in msg


def test_same_ports_refused(monkeypatch):
    monkeypatch.setenv("LAMP_PORT", "8080")
    with pytest.raises(SettingsError, match="LAMP_VIEWER_PORT"):
        load_settings()
    monkeypatch.setenv("LAMP_VIEWER", "false")
    assert load_settings().port == 8080


def test_settings_are_frozen():
    s = Settings()
    with pytest.raises(Exception):
        s.port = 1  # type: ignore[misc]


def test_cli_bad_settings_exit_2(monkeypatch, capsys):
    from app.cli import main

    monkeypatch.setenv("LAMP_PORT", "99999")
    assert main(["serve", "--no-viewer"]) == 2
    assert "LAMP_PORT" in capsys.readouterr().err
