"""The viewer behind a link: ``ViewerConfig.access`` sees each browser's websocket handshake (its
cookies and path); a refused browser gets no session, so nothing of the maps is sent to it."""

from __future__ import annotations

import threading
import time

import pytest


def _open(url: str, **headers):
    import msgspec
    import viser
    from viser._messages import ViewerCameraMessage
    from websockets.sync.client import connect

    ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                 open_timeout=10, additional_headers=headers)
    cam = ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -30.0, 30.0), fov=0.9, near=0.01, far=1000.0,
                              image_height=800, image_width=1280, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))
    ws.send(msgspec.msgpack.encode(cam.as_serializable_dict()))
    got = []
    threading.Thread(target=lambda: [got.append(m) for m in ws], daemon=True).start()
    return ws, got


def _sessions_after(v, before: set, wait: float) -> set:
    end = time.monotonic() + wait
    while time.monotonic() < end:
        if set(v.sessions) - before:
            break
        time.sleep(0.05)
    return set(v.sessions) - before


@pytest.fixture
def guarded(backend):
    from web import start_viewer
    from web.config import ViewerConfig

    seen = []

    def access(path, headers):
        seen.append((path, {k.lower(): v for k, v in headers.items()}))
        return "lamp_viewer=good" in {k.lower(): v for k, v in headers.items()}.get("cookie", "")

    v = start_viewer(backend, port=0, config=ViewerConfig(access=access))
    try:
        yield v, seen
    finally:
        v.stop()


def test_a_browser_without_the_cookie_gets_no_session(guarded):
    v, seen = guarded
    ws, got = _open(v.url)
    try:
        assert _sessions_after(v, set(), 3.0) == set()
        assert seen and seen[0][0] == "/"
        time.sleep(0.5)
        assert not any(b"campus" in m for m in got if isinstance(m, bytes))  # no site of the backend sent
    finally:
        ws.close()


def test_a_browser_with_the_cookie_gets_its_session(guarded):
    v, seen = guarded
    ws, _ = _open(v.url, Cookie="other=1; lamp_viewer=good")
    try:
        assert len(_sessions_after(v, set(), 15.0)) == 1
        assert "lamp_viewer=good" in seen[-1][1]["cookie"]
    finally:
        ws.close()


def test_service_access_accepts_signed_tokens_only():
    from app.security import viewer_access, viewer_token
    from app.settings import load_settings

    assert viewer_access(load_settings()) is None  # no read keys: the viewer is open
    s = load_settings(read_keys="read-key-0123456789abcdef")
    access = viewer_access(s)
    token, _ = viewer_token(s)
    assert access("/", {"Cookie": f"lamp_viewer={token}"})
    assert access(f"/?lamp_token={token}", {})
    assert not access("/", {})
    tampered = token[:-1] + ("1" if token[-1] == "0" else "0")  # (a fixed "0" was the token itself 1 time in 16)
    assert not access("/", {"Cookie": f"lamp_viewer={tampered}"})  # tampered
    old, _ = viewer_token(s, ttl_s=10, now=time.time() - 60)
    assert not access("/", {"Cookie": f"lamp_viewer={old}"})  # expired
    other, _ = viewer_token(load_settings(read_keys="another-key-0123456789abc"))
    assert not access("/", {"Cookie": f"lamp_viewer={other}"})  # signed under other keys
