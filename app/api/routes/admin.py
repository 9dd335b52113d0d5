"""Admin: import, replace, delete and list level maps (``Authorization: Bearer <key>``).

A bundle arrives either as a server-side directory (JSON ``{"path": ...}``, which must lie
inside ``LAMP_DATA_DIR``) or as an upload: a ``.tar.gz`` / ``.tar`` / ``.zip`` archive sent
as the raw body (``Content-Type: application/gzip``, ``application/x-tar``,
``application/zip`` or ``application/octet-stream``) or as the ``file`` field of
``multipart/form-data``.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import selectinload

from lamp_core.bundle import read_meta
from lamp_core.errors import LampError

from ...errors import ApiError, validation_errors
from ...models import Level, Site
from ...schemas import MapImportPath, MapPublic, MapsPublic
from ..deps import AdminDep, ServicesDep, SessionDep
from .common import UPLOAD_BODY_REQUIRED, LevelName, SiteId, body_schema, file_upload, problems

router = APIRouter(prefix="/v1/admin", tags=["admin"], responses=problems(401, 403))

ARCHIVE_TYPES = ("application/gzip", "application/x-gzip", "application/x-tar", "application/zip",
                 "application/x-zip-compressed", "application/octet-stream", "application/x-gtar")

_BODY_DOC = {
    "requestBody": {
        "required": UPLOAD_BODY_REQUIRED,
        "description": "The bundle: a server-side directory (`application/json` `{\"path\": ...}`), an archive "
                       "(`.tar.gz`, `.tar` or `.zip`) as the `file` part of `multipart/form-data` (what generated "
                       "clients send), or the archive as the raw body. The raw body is documented as "
                       "`application/octet-stream`; the route takes the same bytes as " +
                       ", ".join(f"`{t}`" for t in ARCHIVE_TYPES if t != "application/octet-stream") +
                       " too (`curl --data-binary @b.tar.gz -H 'Content-Type: application/gzip'`). Those media "
                       "types are left out of `content` because client generators cannot build a body for them "
                       "(openapi-python-client: 'Unsupported content type'); docs/api.md.",
        "content": {
            "application/json": {"schema": body_schema("MapImportPath", MapImportPath.model_json_schema()),
                                 "example": {"path": "bundles/campus-L1"}},
            "multipart/form-data": {"schema": file_upload("MapUpload", "bundle .tar.gz, .tar or .zip")},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                                    "description": "bundle .tar.gz, .tar or .zip"}},
        },
    }
}


def map_public(level: Level, site_id: str, services) -> MapPublic:
    entry = services.registry.peek(site_id, level.level_name)
    loaded = entry is not None and entry.version == level.version
    # This replica's copy when it serves that version (the row names the importing replica's).
    path = str(entry.bundle_path) if loaded else level.bundle_path
    return MapPublic(site_id=site_id, level_name=level.level_name, version=level.version, sha256=level.sha256,
                     map_id=level.map_id, bundle_path=path, encoder=level.encoder_id,
                     embedding_dim=level.dimension, elevation_m=level.elevation, node_count=level.node_count,
                     edge_count=level.edge_count, simulated=level.simulated, loaded=loaded,
                     created_at=level.created_at, updated_at=level.updated_at,
                     lineage=_lineage(entry.map.meta if loaded else None, path))


def _lineage(meta: dict | None, path: str) -> dict | None:
    """The bundle's ``lineage`` (None for a map built from one capture, or a copy this replica cannot read)."""
    if meta is None:

        try:
            meta = read_meta(path)
        except (LampError, OSError):
            return None
    return meta.get("lineage")


async def _read_import_path(request: Request, services) -> Path:
    """The bundle directory named by a JSON body ``{"path": ...}`` (UTF-8 JSON, RFC 8259)."""
    raw = await request.body()
    try:
        body = MapImportPath.model_validate(json.loads(raw.decode("utf-8") if raw else "null"))
    except UnicodeDecodeError as e:
        raise ApiError("BAD_REQUEST", f"the JSON body is not valid UTF-8 (byte {e.start}): JSON must be "
                                      f"UTF-8 encoded", status=400,
                       errors=[{"pointer": "", "detail": "not UTF-8"}]) from None
    except json.JSONDecodeError as e:
        raise ApiError("BAD_REQUEST", f"malformed JSON body: {e}", status=400,
                       errors=[{"pointer": "", "detail": "not valid JSON"}]) from None
    except ValidationError as e:
        errs = validation_errors([{**x, "loc": ("body", *x.get("loc", ()))} for x in e.errors()])
        raise ApiError("BAD_REQUEST", "invalid request: " + "; ".join(f"{x['pointer'] or '/'}: {x['detail']}"
                                                                     for x in errs), status=400,
                       errors=errs) from None
    return services.store.resolve_server_path(body.path)


async def _receive_archive(request: Request, services, ctype: str, tmp: Path, marker: str = "bundle.json") -> Path:
    """Spool a multipart or raw archive upload into ``tmp`` and extract it; returns the directory in it
    holding ``marker`` (the bundle's, or a capture's ``capture.json``)."""
    with tempfile.SpooledTemporaryFile(max_size=8 << 20, dir=tmp) as spool:
        if ctype == "multipart/form-data":
            form = await request.form(max_files=1, max_fields=10)
            upload = form.get("file")
            if upload is None or isinstance(upload, str):
                raise ApiError("BAD_REQUEST", "multipart upload needs a 'file' field holding the archive",
                               status=400, errors=[{"pointer": "/file", "detail": "missing"}])
            while chunk := await upload.read(1 << 20):
                spool.write(chunk)
            await form.close()
        else:
            async for chunk in request.stream():
                spool.write(chunk)
        spool.seek(0)
        return await run_in_threadpool(services.store.extract_archive, spool, tmp / "x", marker)


async def _import(request: Request, services, mode: str, site_id: str | None = None,
                  level_name: str | None = None):
    """Import from a JSON ``{"path"}`` body, a multipart upload or a raw archive. Uploads live in
    a locked scratch dir (``data/tmp/upload-*``) that is removed afterwards, or at the next
    start-up if the process dies meanwhile."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    store = services.store

    def run(bundle: Path):
        return run_in_threadpool(store.import_bundle, bundle, mode=mode, site_id=site_id, level_name=level_name)

    if ctype == "application/json" or ctype.endswith("+json"):
        return await run(await _read_import_path(request, services))
    if ctype != "multipart/form-data" and ctype not in ARCHIVE_TYPES:
        raise ApiError("UNSUPPORTED_MEDIA_TYPE", f"Content-Type {ctype or '(none)'!r} is not accepted; send "
                                                 f"application/json {{\"path\": ...}}, multipart/form-data "
                                                 f"or an archive (application/gzip, application/zip)")
    with store.upload_dir() as tmp:
        return await run(await _receive_archive(request, services, ctype, tmp))


@router.post("/maps", response_model=MapPublic, status_code=201, summary="Import a level map",
             openapi_extra=_BODY_DOC, responses=problems(400, 409, 413, 415, 422))
async def import_map(request: Request, response: Response, services: ServicesDep, _key: AdminDep) -> MapPublic:
    result = await _import(request, services, "create")
    lv = result.level
    response.headers["Location"] = f"/v1/admin/maps/{result.site_id}/{lv.level_name}"
    return map_public(lv, result.site_id, services)


@router.put("/maps/{site_id}/{level_name}", response_model=MapPublic, summary="Create or replace a level map",
            description="Queries in flight finish on the old version; new queries see the new one "
                        "(`map_version` increments).",
            openapi_extra=_BODY_DOC, responses={**problems(400, 413, 415, 422), 201: {"model": MapPublic}})
async def replace_map(site_id: SiteId, level_name: LevelName, request: Request, response: Response,
                      services: ServicesDep, _key: AdminDep) -> MapPublic:
    result = await _import(request, services, "replace", site_id, level_name)
    if result.created:
        response.status_code = 201
    return map_public(result.level, site_id, services)


_UPDATE_DOC = {
    "requestBody": {
        "required": UPLOAD_BODY_REQUIRED,
        "description": "The new drive: a `lamp-capture/1` directory (capture.json, poses.csv, embeddings.npy; "
                       "or images) as a `.tar.gz`, `.tar` or `.zip` archive, the `file` part of "
                       "`multipart/form-data` or the raw body (as for imports; docs/updates.md).",
        "content": {
            "multipart/form-data": {"schema": file_upload("CaptureUpload", "capture .tar.gz, .tar or .zip")},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                                    "description": "capture .tar.gz, .tar or .zip"}},
        },
    }
}


@router.post("/maps/{site_id}/{level_name}/updates", response_model=MapPublic,
             summary="Update a level map with a new drive",
             description="The served map is updated with the uploaded capture (`lamp update`: the field trains "
                         "on the new views and replays its own outputs on the old traversal; the drive's graph is "
                         "joined where it meets the map) and the result becomes the level's next version, "
                         "swapped in as imports are. Only the current map and the new capture are used. "
                         "Refused updates (`UPDATE_*`, `BAD_CAPTURE`) leave the current version serving. The "
                         "answer's `lineage` names the parent version and the capture's sha256. Synchronous: a "
                         "campus update takes about a minute on 2 cores.",
             openapi_extra=_UPDATE_DOC, responses=problems(400, 404, 409, 413, 415, 422))
async def update_level(site_id: SiteId, level_name: LevelName, request: Request, services: ServicesDep,
                       _key: AdminDep,
                       epochs: Annotated[int | None, Query(ge=1, le=1000, description="passes over the new drive "
                                                                                  "(default 20)")] = None,
                       min_steps: Annotated[int | None, Query(ge=1, le=100000, description="least Adam steps "
                                                                                       "(default 300)")] = None
                       ) -> MapPublic:
    from dataclasses import replace

    from lamp_core.update import UpdateConfig

    cfg = UpdateConfig()
    cfg = replace(cfg, **{k: v for k, v in (("epochs", epochs), ("min_steps", min_steps)) if v is not None})
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "multipart/form-data" and ctype not in ARCHIVE_TYPES:
        raise ApiError("UNSUPPORTED_MEDIA_TYPE", f"Content-Type {ctype or '(none)'!r} is not accepted; send the "
                                                 f"capture archive as multipart/form-data ('file') or as the raw "
                                                 f"body (application/gzip, application/zip)")
    if services.registry.peek(site_id, level_name) is None:  # before reading the upload
        raise ApiError("UNKNOWN_MAP", f"no loaded map for {site_id}/{level_name}: import its bundle first, then "
                                      f"update it")
    with services.store.upload_dir() as tmp:
        capture_dir = await _receive_archive(request, services, ctype, tmp, marker="capture.json")
        result = await run_in_threadpool(services.apply_update, site_id, level_name, capture_dir, tmp, cfg)
    return map_public(result.level, site_id, services)


_FLOORPLAN_DOC = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {"type": "object", "properties": {
            "yaml": {"type": "string", "format": "binary", "description": "Nav2 map.yaml (resolution, origin, "
                                                                          "thresholds; its `image` is ignored)"},
            "image": {"type": "string", "format": "binary", "description": "the occupancy image (PGM or PNG)"}},
            "required": ["yaml", "image"]}}},
    }
}
MAX_FLOORPLAN_PART = 64 << 20


@router.put("/maps/{site_id}/{level_name}/floorplan", response_model=MapPublic,
            summary="Store a floor plan (Nav2 map) with a level",
            description="A ROS 2 Nav2 map (`map.yaml` + PGM/PNG occupancy image, read as Nav2's map_server "
                        "does) becomes the level's floor plan: the viewer draws it under the map and the heatmap "
                        "over its free cells. The level's bundle gets a new version holding it.",
            openapi_extra=_FLOORPLAN_DOC, responses=problems(400, 404, 413, 415, 422))
async def put_floorplan(site_id: SiteId, level_name: LevelName, request: Request, services: ServicesDep,
                        _key: AdminDep) -> MapPublic:
    from lamp_core.floorplan import read_nav2_map

    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "multipart/form-data":
        raise ApiError("UNSUPPORTED_MEDIA_TYPE", f"Content-Type {ctype or '(none)'!r} is not accepted; send "
                                                 f"multipart/form-data with the fields 'yaml' and 'image'")
    with services.store.upload_dir() as tmp:
        form = await request.form(max_files=2, max_fields=4)
        try:
            for field in ("yaml", "image"):
                part = form.get(field)
                if part is None or isinstance(part, str):
                    raise ApiError("BAD_REQUEST", f"the floor plan upload needs a '{field}' file field "
                                                  f"(multipart/form-data: yaml = map.yaml, image = its PGM/PNG)",
                                   status=400, errors=[{"pointer": f"/{field}", "detail": "missing"}])
                data = await part.read(MAX_FLOORPLAN_PART + 1)
                if len(data) > MAX_FLOORPLAN_PART:
                    raise ApiError("PAYLOAD_TOO_LARGE", f"'{field}' is larger than {MAX_FLOORPLAN_PART} bytes")
                (tmp / field).write_bytes(data)
        finally:
            await form.close()
        plan = await run_in_threadpool(read_nav2_map, tmp / "yaml", tmp / "image")
        result = await run_in_threadpool(services.store.attach_floorplan, site_id, level_name, plan)
    return map_public(result.level, site_id, services)


@router.delete("/maps/{site_id}/{level_name}", status_code=204, summary="Delete a level map",
               responses=problems(404))
def delete_map(site_id: SiteId, level_name: LevelName, services: ServicesDep, _key: AdminDep) -> Response:
    services.store.delete(site_id, level_name)
    return Response(status_code=204)


@router.get("/maps", response_model=MapsPublic, summary="List imported maps")
def list_maps(session: SessionDep, services: ServicesDep, _key: AdminDep) -> MapsPublic:
    sites = session.scalars(select(Site).options(selectinload(Site.levels)).order_by(Site.site_id)).all()
    data = [map_public(lv, s.site_id, services) for s in sites for lv in s.levels]
    return MapsPublic(data=data, count=len(data))


@router.get("/maps/{site_id}/{level_name}", response_model=MapPublic, summary="One imported map",
            responses=problems(404))
def get_map(site_id: SiteId, level_name: LevelName, session: SessionDep, services: ServicesDep, _key: AdminDep) -> MapPublic:
    level = session.scalar(select(Level).join(Level.site).where(Site.site_id == site_id,
                                                                 Level.level_name == level_name))
    if level is None:
        raise ApiError("UNKNOWN_MAP", f"no map is imported for {site_id}/{level_name}")
    return map_public(level, site_id, services)

