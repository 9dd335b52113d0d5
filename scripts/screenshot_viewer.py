#!/usr/bin/env python
"""Screenshot of the 3D viewer after a query: writes ``docs/viewer.png``.

Starts the service in-process (``app.main.create_app``, the embedded viewer on a free
port, bound to 127.0.0.1), serves the maps of ``--data-dir`` (building the simulated
``--preset`` demo site there if it holds none), opens the viewer in Debian chromium
(playwright, ``/usr/bin/chromium``), types the goal into the GUI, presses *Search*,
optionally sends one more query through ``POST /v1/query`` so live mode shows it, and
saves a page screenshot.

    python scripts/screenshot_viewer.py                       # demo site 'small' in ./data
    python scripts/screenshot_viewer.py --preset tiny --data-dir /tmp/lamp --out /tmp/v.png
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.1)
    raise SystemExit(f"timed out after {timeout:.0f} s waiting for {what}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=Path("./data"), help="service data dir (LAMP_DATA_DIR)")
    ap.add_argument("--preset", default="small", help="demo preset built when the data dir has no map")
    ap.add_argument("--site", help="site to show (default: the demo's / the first)")
    ap.add_argument("--level", help="level to show (default: the site's first)")
    ap.add_argument("--text", help="goal text (default: the demo's example query)")
    ap.add_argument("--no-live", action="store_true", help="do not send the extra POST /v1/query")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer.png")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds to wait for the maps")
    args = ap.parse_args(argv)

    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise SystemExit("needs the playwright Python package (pip install playwright); "
                         "the browser is Debian chromium, never 'playwright install'")
    if not Path(CHROMIUM).exists():
        raise SystemExit(f"{CHROMIUM} is missing: apt-get install -y --no-install-recommends chromium")
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import load_settings

    settings = load_settings(data_dir=args.data_dir, demo_preset=args.preset, viewer=True,
                             viewer_port=_free_port(), host="127.0.0.1")
    app = create_app(settings)
    with TestClient(app, raise_server_exceptions=False) as client:
        services = app.state.services
        print(f"waiting for the maps in {args.data_dir} (a demo build can take minutes)…", flush=True)
        if not services.readiness.wait(args.timeout):
            raise SystemExit(f"service not ready: {services.readiness.detail}")
        _wait(lambda: services.viewer is not None or services.viewer_error is not None, 60, "the viewer")
        viewer = services.viewer
        if viewer is None:
            raise SystemExit(services.viewer_error)
        example = services.demo_example or {}
        site = args.site or example.get("site_id") or viewer.site_id
        levels = [lv["level_name"] for s in services.backend.list_sites() if s["site_id"] == site
                  for lv in s["levels"]]
        if not levels:
            raise SystemExit(f"site {site!r} is not served; sites: "
                             f"{[s['site_id'] for s in services.backend.list_sites()]}")
        level = args.level or levels[0]
        viewer.select(site, level)
        text = args.text or (example.get("goal") or {}).get("text")
        if not text:
            raise SystemExit("no --text given and the service has no demo example query")

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": args.width, "height": args.height})
                page.goto(viewer.url, timeout=60_000)
                _wait(lambda: viewer.server.get_clients(), 60, "the browser to connect")
                page.get_by_text("Goal", exact=True).locator(
                    "xpath=ancestor::*[.//input[contains(@class,'TextInput-input')]][1]"
                    "//input[contains(@class,'TextInput-input')]").fill(text, timeout=30_000)
                _wait(lambda: viewer.gui["text"].value == text, 30, "the goal text to reach the viewer")
                page.get_by_role("button", name="Search").click(timeout=30_000)
                _wait(lambda: viewer.last_text == text and "Answered" in viewer.gui["status"].content,
                      300, "the query to be answered and drawn")
                if not args.no_live and example.get("site_id") == site:
                    r = client.post("/v1/query", json=example)
                    if r.status_code == 200:
                        services.engine.feed.flush(10)
                        viewer.wait_live(10)
                    else:
                        print(f"live example query failed ({r.status_code}): {r.text[:200]}", file=sys.stderr)
                for close in page.locator(".mantine-Notification-closeButton").all():
                    try:
                        close.click(timeout=2_000)
                    except Exception:  # noqa: BLE001 - a notification may close by itself
                        pass
                page.wait_for_timeout(2_000)  # let the software renderer finish the frame
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
            finally:
                browser.close()
        resp = viewer.last_response or {}
        goal = resp.get("goal") or {}
        print(f"wrote {args.out} — {site}/{level}, goal {text!r}: score {goal.get('score')}, "
              f"kappa {goal.get('kappa')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
