"""Session fixtures shared by the whole suite."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_site(tmp_path_factory) -> dict:
    """The ``tiny`` simulated site, simulated and built once per test session.

    Returns ``{"capture": Path, "bundle": Path, "truth": dict, "report": dict}``.
    """
    from lamp_core.build import BuildConfig, build_map
    from lamp_core.capture import read_capture
    from lamp_core.sim import write_sim

    root = tmp_path_factory.mktemp("tiny-site")
    cap_dir = write_sim(root / "capture", preset="tiny", seed=0)
    _, report = build_map(read_capture(cap_dir), BuildConfig.preset("tiny"), root / "bundle", progress=False,
                          with_baseline=True)  # the explicit baseline's evaluation part, for eval tests
    truth = json.loads((Path(cap_dir) / "truth.json").read_text())
    return {"capture": Path(cap_dir), "bundle": root / "bundle", "truth": truth, "report": report}
