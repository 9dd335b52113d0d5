#!/usr/bin/env python
"""Screenshot of a cross-level route in the 3D viewer: writes ``docs/viewer-site.png``.

Starts the service in-process with the embedded viewer (127.0.0.1, a free port), serving the
maps of ``--data-dir`` (building the simulated 3-level ``building`` demo there if it holds no
map: a simulated sensor, not real images), opens the viewer in Debian chromium (playwright),
ticks *All levels* (every level stacked by elevation), types the goal, presses *Search* and
saves the page: the legs on their levels and the lift ride as a vertical segment.

    python scripts/screenshot_site.py --data-dir /tmp/lamp-building
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from screenshot_viewer import CHROMIUM, CHROMIUM_ARGS, _free_port, _wait  # noqa: E402 - same directory


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=Path("./data-building"), help="service data dir")
    ap.add_argument("--level", default="L1", help="level the start is on (shown with the others stacked)")
    ap.add_argument("--text", default="where can I make copies", help="goal text")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer-site.png")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds to wait for the maps")
    args = ap.parse_args(argv)

    from playwright.sync_api import sync_playwright
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import load_settings

    settings = load_settings(data_dir=args.data_dir, demo_preset="building", viewer=True, viewer_port=_free_port(),
                             host="127.0.0.1", torch_threads=1)
    app = create_app(settings)
    with TestClient(app, raise_server_exceptions=False):
        services = app.state.services
        print(f"waiting for the maps in {args.data_dir} (a demo build can take minutes)…", flush=True)
        if not services.readiness.wait(args.timeout):
            raise SystemExit(f"service not ready: {services.readiness.detail}")
        _wait(lambda: services.viewer is not None or services.viewer_error is not None, 60, "the viewer")
        viewer = services.viewer
        if viewer is None:
            raise SystemExit(services.viewer_error)
        site = "sim-building"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": args.width, "height": args.height})
                page.goto(viewer.url, timeout=60_000)
                session = viewer.session(timeout=60)
                _wait(lambda: session.site_id is not None, 60, "the first level to be drawn")
                session.select(site, args.level)
                page.get_by_text("All levels", exact=True).click(timeout=30_000)
                _wait(lambda: bool(session.layers.site.levels), 30, "the other levels to be drawn")
                page.get_by_text("Goal", exact=True).locator(
                    "xpath=ancestor::*[.//input[contains(@class,'TextInput-input')]][1]"
                    "//input[contains(@class,'TextInput-input')]").fill(args.text, timeout=30_000)
                _wait(lambda: session.query_panel.text.value == args.text, 30, "the goal text to reach the viewer")
                page.get_by_role("button", name="Search").click(timeout=30_000)
                _wait(lambda: session.last_text == args.text and "Answered" in session.status.status.content,
                      300, "the query to be answered and drawn")
                page.get_by_text("Show heatmap", exact=True).click(timeout=30_000)  # it is the shown level's only
                _wait(lambda: not session.heatmap_panel.show.value, 30, "the heatmap to be hidden")
                cam = session.client.camera  # oblique and low, so the stacked levels and the lift ride show
                e = session.frame.extent
                cam.position = (0.2 * e, -1.15 * e, 0.42 * e)
                cam.look_at = (-0.05 * e, 0.0, 3.0)
                cam.up_direction = (0.0, 0.0, 1.0)
                for close in page.locator(".mantine-Notification-closeButton").all():
                    try:
                        close.click(timeout=2_000)
                    except Exception:  # noqa: BLE001 - a notification may close by itself
                        pass
                page.wait_for_timeout(2_500)  # let the software renderer finish the frame
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
            finally:
                browser.close()
        resp = session.last_response or {}
        print(f"wrote {args.out} — start on {args.level}, goal {args.text!r} on {resp.get('level_name')}: legs "
              f"{[lg['level_name'] for lg in resp.get('legs') or []]}, transitions "
              f"{[(t['type'], t['id']) for t in resp.get('transitions') or []]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
