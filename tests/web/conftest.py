"""Fixtures of the viewer tests: the fake backend of ``web_fakes`` and a running viewer."""

from __future__ import annotations

import numpy as np
import pytest

from web_fakes import FakeBackend, loop_map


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
