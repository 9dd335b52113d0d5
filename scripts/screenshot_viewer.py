#!/usr/bin/env python
"""Screenshots of the 3D viewer after a query: writes ``docs/viewer.png`` (the camera as the
viewer frames the result) and ``docs/viewer-top.png`` (after *Top-down*).

Starts the service in-process (``app.main.create_app``, the embedded viewer on a free
port, bound to 127.0.0.1), serves the maps of ``--data-dir`` (building the simulated
``--preset`` demo site there if it holds none), sends a few robots' queries through
``POST /v1/query`` (with ``client_id``) so the live fleet layer has something to show,
opens the viewer in Debian chromium (playwright, ``/usr/bin/chromium``), types the goal
into this browser's GUI, presses *Search* and saves page screenshots.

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


def _fleet(client, services, viewer, example: dict) -> None:
    """Three robots ask for other goals from the example's start (the live fleet layer)."""
    site = example["site_id"]
    m = services.backend.get_map(site, example["start"]["level_name"])
    texts = [t for t in ("a bench", "a parked car", "a bicycle rack") if t != example["goal"].get("text")]
    for i, t in enumerate(texts):
        body = {**example, "goal": {"text": t}, "client_id": f"amr-0{i + 1}"}
        p = m.graph.poses[(i + 1) * len(m.graph.poses) // (len(texts) + 1)]
        body["start"] = {"level_name": example["start"]["level_name"],
                         "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}, "yaw": 0.0}
        r = client.post("/v1/query", json=body)
        if r.status_code != 200:
            print(f"fleet query failed ({r.status_code}): {r.text[:200]}", file=sys.stderr)
    services.engine.feed.flush(10)
    viewer.wait_live(10)


def _close_notifications(page) -> None:
    """Hide toasts (viser's own "Software WebGL rendering detected" notice in headless chromium)."""
    page.add_style_tag(content="[class*='Notification'] { display: none !important; }")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=Path("./data"), help="service data dir (LAMP_DATA_DIR)")
    ap.add_argument("--preset", default="small", help="demo preset built when the data dir has no map")
    ap.add_argument("--site", help="site to show (default: the demo's / the first)")
    ap.add_argument("--level", help="level to show (default: the site's first)")
    ap.add_argument("--text", help="goal text (default: the demo's example query)")
    ap.add_argument("--no-live", action="store_true", help="do not send the robots' POST /v1/query")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer.png")
    ap.add_argument("--out-top", type=Path, default=ROOT / "docs" / "viewer-top.png",
                    help="screenshot after the Top-down button (empty: none)")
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
        sites = services.backend.list_sites()
        site = args.site or example.get("site_id") or (sites[0]["site_id"] if sites else None)
        levels = [lv["level_name"] for s in sites if s["site_id"] == site for lv in s["levels"]]
        if not levels:
            raise SystemExit(f"site {site!r} is not served; sites: {[s['site_id'] for s in sites]}")
        level = args.level or levels[0]
        text = args.text or (example.get("goal") or {}).get("text")
        if not text:
            raise SystemExit("no --text given and the service has no demo example query")
        if not args.no_live and example.get("site_id") == site:
            _fleet(client, services, viewer, example)

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
            try:
                page = browser.new_page(viewport={"width": args.width, "height": args.height})
                page.goto(viewer.url, timeout=60_000)
                session = viewer.session(None, timeout=60)  # this browser's view
                if not session.ready.wait(120):
                    raise SystemExit("the viewer did not draw the first view")
                if (session.site_id, session.level) != (site, level):
                    session.select(site, level)
                page.get_by_text("Goal", exact=True).locator(
                    "xpath=ancestor::*[.//input[contains(@class,'TextInput-input')]][1]"
                    "//input[contains(@class,'TextInput-input')]").fill(text, timeout=30_000)
                _wait(lambda: session.query_panel.text.value == text, 30, "the goal text to reach the viewer")
                page.get_by_role("button", name="Search").click(timeout=30_000)
                _wait(lambda: session.last_text == text and "Answered" in session.status.status.content,
                      300, "the query to be answered and drawn")
                _close_notifications(page)
                page.wait_for_timeout(2_500)  # let the software renderer finish the frame
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
                if args.out_top:
                    page.get_by_role("button", name="Top-down").click(timeout=30_000)
                    page.wait_for_timeout(2_500)
                    page.screenshot(path=str(args.out_top))
            finally:
                browser.close()
        resp = session.last_response or {}
        goal = resp.get("goal") or {}
        plan = getattr(session.lamp_map, "floorplan", None)
        print(f"wrote {args.out}" + (f" and {args.out_top}" if args.out_top else "") +
              f" — {site}/{level}, floor plan {'yes' if plan is not None else 'no (traversed area)'}, goal "
              f"{text!r}: score {goal.get('score')}, kappa {goal.get('kappa')}; "
              f"{len(viewer.live.entries)} fleet queries listed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
