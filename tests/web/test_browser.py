"""The viewer in real browsers (Debian chromium driven by playwright, WebGL in software).

Two pages at once, as two operators. Page A clicks the scene (its start moves), types a
goal, presses Search: A's frame shows the viridis heatmap and the orange/magenta routes,
B's shows none of it and B's start did not move. Then a robot's query (with a client_id)
arrives on the live feed: both frames show its route.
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


def _hue_like(img: np.ndarray, rgb, tol_deg: float = 12.0) -> np.ndarray:
    """Saturated pixels of ``rgb``'s hue (WebGL shades line colours but keeps their hue)."""
    import colorsys

    h0 = colorsys.rgb_to_hsv(*(np.asarray(rgb, float) / 255))[0]
    c = img[..., :3].astype(float) / 255
    mx, mn = c.max(-1), c.min(-1)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0)
    hsv = np.vectorize(lambda r, g, b: colorsys.rgb_to_hsv(r, g, b)[0])(c[..., 0], c[..., 1], c[..., 2])
    d = np.abs(((hsv - h0) + 0.5) % 1.0 - 0.5) * 360
    return (d < tol_deg) & (sat > 0.3) & (mx > 0.5)


def _goal_box(page):
    return page.get_by_text("Goal", exact=True).locator(
        "xpath=ancestor::*[.//input[contains(@class,'TextInput-input')]][1]//input[contains(@class,'TextInput-input')]")


def test_two_pages_own_queries_and_a_shared_live_layer():
    sync_playwright = _playwright()
    backend = FakeBackend([loop_map(n=60, radius=20.0)], goal_offset=(-4.0, -3.0, 0.0))  # fine path 5 m
    viewer = start_viewer(backend, port=0)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
            try:
                pages = []
                for _ in range(2):
                    page = browser.new_page(viewport={"width": 1100, "height": 760})
                    page.goto(viewer.url, timeout=30_000)
                    n = len(pages) + 1
                    _wait(lambda: len(viewer.sessions) >= n, 30, f"browser {n} to connect")
                    pages.append(page)
                a_page, b_page = pages
                a, b = sorted(viewer.sessions.values(), key=lambda s: s.client_id)
                assert a.ready.wait(30) and b.ready.wait(30)
                b_start = b.start_pose.copy()
                # Page A: a click on the canvas moves A's start (not B's).
                before = a.start_pose.copy()
                a_page.wait_for_timeout(500)
                a_page.mouse.click(560, 420)
                _wait(lambda: not np.allclose(a.start_pose, before), 20, "the click to move A's start")
                assert a.start_pose[2] == pytest.approx(a.start_plane_z)
                _goal_box(a_page).fill("red fire extinguisher", timeout=20_000)
                _wait(lambda: a.query_panel.text.value == "red fire extinguisher", 10, "the text to reach Python")
                a_page.get_by_role("button", name="Search").click(timeout=20_000)
                _wait(lambda: a.layers.heatmap.image is not None and "Answered" in a.status.status.content, 30,
                      "A's query to be drawn")
                sent = backend.requests[-1]
                assert sent["goal"]["text"] == "red fire extinguisher"
                np.testing.assert_allclose([sent["start"]["pose"]["position"][k] for k in "xyz"], a.start_pose[:3])
                # B is untouched: no goal, no heatmap, its own start, its own empty goal box.
                assert b.layers.query.goal is None and b.layers.heatmap.image is None and b.last_response is None
                np.testing.assert_allclose(b.start_pose, b_start)
                assert _goal_box(b_page).input_value() == ""
                a.heatmap_panel.opacity.value = 1.0  # exact viridis colours in A's frame
                a_page.wait_for_timeout(700)
                e = a.frame.extent  # straight down on the level's centre (+z forward = world -z)
                top = dict(wxyz=(0.0, 1.0, 0.0, 0.0), position=(0.0, 0.0, 1.3 * e), fov=0.9, transport_format="png",
                           timeout=60)
                # A's own routes, before a live route can lie over them (robots drive the same roads,
                # so the live line may cover the coarse one wherever they share an edge).
                own = a.client.get_render(420, 420, **top)
                # A robot's query on the shared live feed reaches both pages.
                r = {**a.build_request("the loading dock"), "client_id": "amr-07"}
                backend.publish(r, backend.answer(r))
                assert viewer.wait_live(10)
                for s in (a, b):
                    _wait(lambda s=s: "amr-07" in s.layers.live.tags, 10, "the live layer")
                a_page.wait_for_timeout(700)
                renders = [s.client.get_render(420, 420, **top) for s in (a, b)]
            finally:
                browser.close()
    finally:
        viewer.stop()

    from PIL import Image
    dump = os.environ.get("LAMP_RENDER_DUMP")
    if dump:
        Image.fromarray(np.concatenate([own, *renders], 1)).save(dump, format="png")
    img_a, img_b = renders
    assert img_a.shape == img_b.shape == (420, 420, 4)
    # B never searched: the robot's route is all it shows in the live colour's hue (A has it too, under
    # its own heatmap, whose teal would match the hue: checked on A's live layer handles above).
    assert _hue_like(img_b, C.client_color("amr-07")).sum() > 100, "B does not show the live route"
    # A: the viridis heatmap (a gradient) and its routes; B: none of them.
    t, dist = C.viridis_scalar(img_a[img_a[..., 3] > 0])
    vir = dist < 12
    assert vir.sum() > 3000 and (t[vir] < 0.35).sum() > 100 and (t[vir] > 0.65).sum() > 100
    assert _near(own, C.COARSE_PATH_COLOR, 40).sum() > 50 and _near(own, C.FINE_PATH_COLOR, 40).sum() > 5
    assert _near(img_b, C.COARSE_PATH_COLOR, 40).sum() == 0 and _near(img_b, C.FINE_PATH_COLOR, 40).sum() == 0
    _, dist_b = C.viridis_scalar(img_b[img_b[..., 3] > 0])
    assert (dist_b < 12).mean() < 0.05, "B shows a heatmap it never asked for"
