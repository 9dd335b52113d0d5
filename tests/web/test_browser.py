"""The viewer in a real browser (Debian chromium driven by playwright, WebGL in software).

Clicks the scene (the start moves), types a goal into the GUI's text box, presses Search,
and checks the frame the browser renders: the viridis heatmap and the coarse (orange) and
fine (magenta) paths are drawn.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from web_fakes import FakeBackend, loop_map
from web import colors as C
from web import start_viewer

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _playwright():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing: apt-get install -y --no-install-recommends chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the playwright Python package is missing: pip install playwright "
                    "(its browsers are not needed: Debian chromium is used)")
    return sync_playwright


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _near(img: np.ndarray, rgb, tol: float) -> np.ndarray:
    return np.linalg.norm(img[..., :3].astype(float) - np.asarray(rgb, float), axis=-1) < tol


def test_search_in_browser_draws_heatmap_and_paths():
    sync_playwright = _playwright()
    backend = FakeBackend([loop_map(n=60, radius=20.0)], goal_offset=(-4.0, -3.0, 0.0))  # fine path 5 m
    viewer = start_viewer(backend, port=0)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(viewer.url, timeout=30_000)
                _wait(lambda: viewer.server.get_clients(), 30, "the browser to connect")
                # A click on the canvas moves the start onto the level's camera plane.
                before = viewer.start_pose.copy()
                page.wait_for_timeout(500)
                page.mouse.click(500, 420)
                _wait(lambda: not np.allclose(viewer.start_pose, before), 20, "the click to move the start")
                lo, hi = backend.get_map("campus", "L1").bounds()
                assert viewer.start_pose[2] == pytest.approx(viewer.start_plane_z)
                assert np.all(viewer.start_pose[:2] > lo[:2] - viewer.extent)
                assert np.all(viewer.start_pose[:2] < hi[:2] + viewer.extent)
                goal = page.get_by_text("Goal", exact=True).locator(
                    "xpath=ancestor::*[.//input[contains(@class,'TextInput-input')]][1]"
                    "//input[contains(@class,'TextInput-input')]")
                goal.fill("red fire extinguisher", timeout=20_000)
                _wait(lambda: viewer.gui["text"].value == "red fire extinguisher", 10, "the text to reach Python")
                page.get_by_role("button", name="Search").click(timeout=20_000)
                _wait(lambda: backend.requests and "heatmap" in viewer.drawn
                      and "Answered" in viewer.gui["status"].content, 30, "the query to be drawn")
                assert backend.requests[-1]["goal"]["text"] == "red fire extinguisher"
                sent = backend.requests[-1]["start"]["pose"]["position"]
                np.testing.assert_allclose([sent["x"], sent["y"], sent["z"]], viewer.start_pose[:3])
                page.wait_for_timeout(500)

                client = next(iter(viewer.server.get_clients().values()))
                # Straight down on the level's centre (OpenCV camera: +z forward = world -z).
                e = viewer.extent
                img = client.get_render(480, 480, wxyz=(0.0, 1.0, 0.0, 0.0), position=(0.0, 0.0, 1.3 * e),
                                        fov=0.9, transport_format="png", timeout=60)
            finally:
                browser.close()
    finally:
        viewer.stop()

    from PIL import Image
    Image.fromarray(img).save(os.environ.get("LAMP_RENDER_DUMP", "/dev/null"), format="png")
    assert img.shape == (480, 480, 4)
    opaque = img[..., 3] > 0
    t, dist = C.viridis_scalar(img[opaque])
    viridis_like = dist < 12
    assert viridis_like.mean() > 0.3, f"only {viridis_like.mean():.0%} of drawn pixels look viridis"
    # A gradient, not one flat colour: low and high similarities both show.
    assert (t[viridis_like] < 0.35).sum() > 200 and (t[viridis_like] > 0.65).sum() > 200
    assert _near(img, C.COARSE_PATH_COLOR, 40).sum() > 50, "coarse path (orange) not visible"
    assert _near(img, C.FINE_PATH_COLOR, 40).sum() > 5, "fine path (magenta) not visible"
