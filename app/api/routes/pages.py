"""The landing page and the problem-type descriptions (``/problems/<slug>``)."""

from __future__ import annotations

import html

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from ...errors import PROBLEM_TYPES, ApiError, problem_by_slug
from ..deps import ServicesDep

router = APIRouter(include_in_schema=False)

_STYLE = ("body{font-family:system-ui,sans-serif;max-width:46rem;margin:2rem auto;padding:0 1rem;"
          "line-height:1.5;color:#222}code{background:#f3f3f3;padding:0 .25rem}"
          ".note{background:#fff6d5;padding:.5rem 1rem;border-left:4px solid #e0b000}")


@router.get("/", response_class=HTMLResponse)
def landing(request: Request, services: ServicesDep) -> HTMLResponse:
    rd = services.readiness
    host = request.url.hostname or "127.0.0.1"
    viewer = services.viewer_url(host)
    sites = services.backend.list_sites()
    simulated = any(s.get("simulated") for s in sites)
    items = "".join(
        f"<li><code>{html.escape(s['site_id'])}</code>: "
        + ", ".join(html.escape(lv["level_name"]) + f" ({lv['node_count']} nodes)" for lv in s["levels"])
        + (" — <em>simulated sensor</em>" if s.get("simulated") else "") + "</li>" for s in sites)
    viewer_html = (f'<a href="{html.escape(viewer)}">{html.escape(viewer)}</a>' if viewer
                   else f"not running ({html.escape(services.viewer_error or 'disabled or not started yet')})")
    body = f"""<!doctype html><html><head><meta charset="utf-8"><title>LAMP service</title>
<style>{_STYLE}</style></head><body>
<h1>LAMP — implicit language map service</h1>
<p>Status: <strong>{html.escape(rd.state)}</strong> — {html.escape(rd.detail)}</p>
<ul>
<li>API documentation: <a href="/docs">/docs</a> (OpenAPI: <a href="/openapi.json">/openapi.json</a>,
  <a href="/redoc">/redoc</a>)</li>
<li>3D viewer: {viewer_html}</li>
<li>Sites: <a href="/v1/sites">/v1/sites</a> · health: <a href="/livez">/livez</a>,
  <a href="/readyz">/readyz</a> · metrics: <a href="/metrics">/metrics</a></li>
</ul>
<h2>Loaded maps</h2><ul>{items or "<li>none yet</li>"}</ul>
{'<p class="note">The demo site is <strong>simulated</strong>: its sensor is a simulated semantic camera '
 '(text embeddings of visible objects), not real images. Real sites use open_clip on real images.</p>'
 if simulated or services.settings.demo_preset != "none" else ""}
<p>Query it: <code>POST /v1/query</code> with <code>{{"site_id", "goal": {{"text"}}, "start": {{"level_name",
"position", "yaw"}}}}</code> — see the examples in <a href="/docs#/query/query">/docs</a>.</p>
</body></html>"""
    return HTMLResponse(body)


@router.get("/problems", response_class=HTMLResponse)
def problems_index() -> HTMLResponse:
    rows = "".join(f'<tr><td><a href="{t.type_uri}"><code>{t.code}</code></a></td><td>{t.status}</td>'
                   f"<td>{html.escape(t.title)}</td></tr>" for t in PROBLEM_TYPES.values())
    return HTMLResponse(f"<!doctype html><html><head><meta charset='utf-8'><title>LAMP problem types</title>"
                        f"<style>{_STYLE}</style></head><body><h1>Problem types</h1>"
                        f"<table><tr><th>code</th><th>status</th><th>title</th></tr>{rows}</table></body></html>")


@router.get("/problems/{slug}", response_class=HTMLResponse)
def problem_page(slug: str) -> HTMLResponse:
    t = problem_by_slug(slug)
    if t is None:
        raise ApiError("NOT_FOUND", f"no problem type {slug!r}")
    return HTMLResponse(f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(t.title)}</title>"
                        f"<style>{_STYLE}</style></head><body><h1>{html.escape(t.title)}</h1>"
                        f"<p><code>code: {t.code}</code> · HTTP {t.status}</p><p>{html.escape(t.description)}</p>"
                        f"<p><a href='/problems'>All problem types</a></p></body></html>")
