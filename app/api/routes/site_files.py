"""Admin: import a site's site file (``lamp-site/1``: levels, lifts, stairs; ``Authorization: Bearer <key>``).

The file, YAML or JSON, is the ``file`` part of ``multipart/form-data`` (what generated clients
send; the part's file name names it in error messages) or the raw body (``Content-Type``
``application/yaml``, ``application/x-yaml``, ``text/yaml``, ``application/json``, ``text/plain`` or
``application/octet-stream``; ``X-Filename`` may name it). Each import is the site file's next version; the site's maps
must be imported first (every declared level), since lift doors and stair ends are checked
against them.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from ...errors import ApiError
from ...site_plans import MAX_SITE_FILE_BYTES
from ..deps import AdminDep, ServicesDep
from .common import UPLOAD_BODY_REQUIRED, body_schema, file_upload, problems

router = APIRouter(prefix="/v1/admin/sites", tags=["admin"], responses=problems(401, 403))

SITE_FILE_TYPES = ("application/yaml", "application/x-yaml", "text/yaml", "text/x-yaml", "application/json",
                   "text/plain", "application/octet-stream")
_EXAMPLE = "format: lamp-site/1\nsite: sim-building\nlevels: {...}\n"
_BODY_DOC = {"requestBody": {
    "required": UPLOAD_BODY_REQUIRED,
    "description": "The site file (YAML or JSON, docs/sites.md): the `file` part of `multipart/form-data` (what "
                   "generated clients send), a JSON object (`application/json`), or the raw file "
                   "(`application/octet-stream`). The route takes the raw file as " +
                   ", ".join(f"`{t}`" for t in SITE_FILE_TYPES if t not in ("application/json",
                                                                              "application/octet-stream")) +
                   " too (`curl --data-binary @site.yaml -H 'Content-Type: application/yaml'`); those media types "
                   "are left out of `content` because client generators cannot build a body for them "
                   "(openapi-python-client: 'Unsupported content type'); docs/api.md.",
    "content": {
        "multipart/form-data": {"schema": file_upload("SiteFileUpload", "the site file (YAML or JSON)")},
        "application/json": {"schema": body_schema("SiteFileJson", {
            "type": "object", "additionalProperties": True, "description": "The site file as a JSON object."}),
                             "example": {"format": "lamp-site/1", "site": "sim-building", "levels": {}}},
        "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                                "description": "the site file (YAML or JSON)"},
                                     "example": _EXAMPLE},
    }}}
async def _multipart_file(request: Request) -> tuple[bytes, str | None]:
    """The ``file`` part of a multipart body and its file name."""
    form = await request.form(max_files=1, max_fields=4)
    try:
        part = form.get("file")
        if part is None or isinstance(part, str):
            raise ApiError("BAD_REQUEST", "multipart upload needs a 'file' field holding the site file",
                           status=400, errors=[{"pointer": "/file", "detail": "missing"}])
        return await part.read(MAX_SITE_FILE_BYTES + 1), part.filename  # more: PAYLOAD_TOO_LARGE
    finally:
        await form.close()


@router.put("/{site_id}/site-file", summary="Import (or replace) the site file of a site",
            operation_id="put_site_file", openapi_extra=_BODY_DOC, responses=problems(400, 404, 413, 415, 422))
async def put_site_file(site_id: str, request: Request, services: ServicesDep, _admin: AdminDep) -> dict:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    name = request.headers.get("x-filename")
    if ctype == "multipart/form-data":
        body, filename = await _multipart_file(request)
        name = name or filename
    elif ctype in SITE_FILE_TYPES:
        body = await request.body()
    else:
        raise ApiError("UNSUPPORTED_MEDIA_TYPE", f"Content-Type {ctype or '(none)'!r} is not accepted; send the "
                                                 f"site file as application/yaml or application/json")
    return await run_in_threadpool(services.engine.sites.import_text, site_id, body, (name or "site file")[:200])
