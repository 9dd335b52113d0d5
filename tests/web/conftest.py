"""Fixtures of the viewer tests: the fake backend of ``web_fakes``, a running viewer, and
browser sessions opened by headless websocket clients (real viser client handles)."""

from __future__ import annotations

import numpy as np
import pytest

from web_fakes import FakeBackend, HeadlessClient, loop_map


@pytest.fixture
def backend() -> FakeBackend:
    return FakeBackend([loop_map("campus", "L1"), loop_map("campus", "L2", n=40, elevation=4.0, seed=1),
                        loop_map("depot", "B1", n=30, radius=10.0, seed=2, offset=np.zeros(3))])


@pytest.fixture
def viewer(backend):
    from web import start_viewer

    v = start_viewer(backend, port=0)
    try:
        yield v
    finally:
        v.stop()


@pytest.fixture
def connect():
    """``connect(viewer) -> ClientSession``: a new headless browser and its session, ready."""
    clients = []

    def open_session(v):
        before = set(v.sessions)
        c = HeadlessClient(v.url)
        clients.append(c)
        import time

        end = time.monotonic() + 15
        while time.monotonic() < end:
            new = set(v.sessions) - before
            if new:
                s = v.sessions[new.pop()]
                assert s.ready.wait(max(0.0, end - time.monotonic())), "the session did not finish drawing"
                return s
            time.sleep(0.02)
        raise AssertionError("the headless client got no viewer session")

    yield open_session
    for c in clients:
        c.close()


@pytest.fixture
def session(viewer, connect):
    return connect(viewer)
