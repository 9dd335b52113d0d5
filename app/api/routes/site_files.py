"""Admin: import a site's site file (``lamp-site/1``: levels, lifts, stairs; ``Authorization: Bearer <key>``).

The body is the file itself, YAML or JSON (``Content-Type`` ``application/yaml``,
``application/x-yaml``, ``text/yaml``, ``application/json`` or ``text/plain``); ``X-Filename``
may name it for error messages. Each import is the site file's next version; the site's maps
must be imported first (every declared level), since lift doors and stair ends are checked
against them.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from ...errors import ApiError
from ..deps import AdminDep, ServicesDep
from .common import problems

router = APIRouter(prefix="/v1/admin/sites", tags=["admin"], responses=problems(401, 403))

SITE_FILE_TYPES = ("application/yaml", "application/x-yaml", "text/yaml", "text/x-yaml", "application/json",
                   "text/plain")
_BODY_DOC = {"requestBody": {"required": True, "content": {
    t: {"schema": {"type": "string"}, "example": "format: lamp-site/1\nsite: sim-building\nlevels: {...}\n"}
    for t in ("application/yaml", "application/json")}}}


@router.put("/{site_id}/site-file", summary="Import (or replace) the site file of a site",
            operation_id="put_site_file", openapi_extra=_BODY_DOC, responses=problems(404, 413, 415, 422))
async def put_site_file(site_id: str, request: Request, services: ServicesDep, _admin: AdminDep) -> dict:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in SITE_FILE_TYPES:
        raise ApiError("UNSUPPORTED_MEDIA_TYPE", f"Content-Type {ctype or '(none)'!r} is not accepted; send the "
                                                 f"site file as application/yaml or application/json")
    body = await request.body()
    name = (request.headers.get("x-filename") or "site file")[:200]
    return await run_in_threadpool(services.engine.sites.import_text, site_id, body, name)
