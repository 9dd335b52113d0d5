"""Sites, levels, graph nodes/edges and similarity heatmaps (read-only)."""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np

from fastapi import APIRouter, Query, Response
from sqlalchemy import func, select
from sqlalchemy.orm import selectinload

from lamp_core.ros import base_pose

from ...errors import ApiError, not_ready
from ...heatmap import png_bytes
from ...models import Edge, Level, Node, Site
from ...schemas import (Bounds, EdgePublic, EdgesPublic, HeatmapPublic, LevelPublic, NodePublic, NodesPublic,
                        Point, Pose, Quaternion, SitePublic, SitesPublic)
from ..deps import ServicesDep, SessionDep
from .common import LevelName, SiteId, problems

router = APIRouter(prefix="/v1/sites", tags=["sites"])

MAX_OFFSET = 2**31 - 1
"""Largest page offset (SQL offsets are 64-bit integers; no level has 2^31 rows)."""
Offset = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="Rows to skip (at most 2^31 - 1).")]
MAX_URL_TEXT = 4096
"""Longest heatmap text (characters): even percent-encoded (<= 9 bytes a character) it stays
within the HTTP server's 64 KiB request line; the service's own limit (LAMP_MAX_TEXT_LENGTH,
default 1000) applies first."""
MAX_HEIGHT_M = 10_000.0
"""Largest |height| (m) of a heatmap's camera plane: far beyond any level, still finite in the field."""


def _bounds(b: dict | None) -> Bounds | None:
    if not b or "min" not in b or "max" not in b:
        return None
    lo, hi = b["min"], b["max"]
    return Bounds(min=Point(x=lo[0], y=lo[1], z=lo[2]), max=Point(x=hi[0], y=hi[1], z=hi[2]))


def level_public(level: Level, site_id: str, services) -> LevelPublic:
    entry = services.registry.peek(site_id, level.level_name)  # in memory now: a listing never loads a level
    loaded = entry is not None and entry.version == level.version
    return LevelPublic(level_name=level.level_name, elevation_m=level.elevation, bounds=_bounds(level.bounds),
                       node_count=level.node_count, edge_count=level.edge_count, encoder=level.encoder_id,
                       embedding_dim=level.dimension, bundle_version=level.version, simulated=level.simulated,
                       map_id=level.map_id, sha256=level.sha256, loaded=loaded, updated_at=level.updated_at)


def site_public(site: Site, services) -> SitePublic:
    levels = [level_public(lv, site.site_id, services) for lv in site.levels]
    version, transitions = services.engine.sites.transitions(site.site_id)
    return SitePublic(site_id=site.site_id, levels=levels, simulated=any(lv.simulated for lv in levels),
                      site_version=version, transitions=transitions)


def _site(session, site_id: str, services) -> Site:
    site = session.scalar(select(Site).options(selectinload(Site.levels)).where(Site.site_id == site_id))
    if site is None:
        if not services.readiness.ready:
            raise not_ready()
        known = session.scalars(select(Site.site_id).order_by(Site.site_id).limit(20)).all()
        raise ApiError("UNKNOWN_SITE", f"no site {site_id!r}; known sites: {', '.join(known) or 'none'}",
                       errors=[{"pointer": "/path/site_id", "detail": "unknown site"}])
    return site


def _level(site: Site, level_name: str) -> Level:
    for lv in site.levels:
        if lv.level_name == level_name:
            return lv
    raise ApiError("UNKNOWN_LEVEL", f"site {site.site_id!r} has no level {level_name!r}; levels: "
                                    f"{', '.join(lv.level_name for lv in site.levels)}",
                   errors=[{"pointer": "/path/level_name", "detail": "unknown level"}])


@router.get("", response_model=SitesPublic, summary="List sites")
def list_sites(session: SessionDep, services: ServicesDep) -> SitesPublic:
    sites = session.scalars(select(Site).options(selectinload(Site.levels)).order_by(Site.site_id)).all()
    data = [site_public(s, services) for s in sites]
    return SitesPublic(data=data, count=len(data))


@router.get("/{site_id}", response_model=SitePublic, summary="One site and its levels",
            responses=problems(404, 503))
def get_site(site_id: SiteId, session: SessionDep, services: ServicesDep) -> SitePublic:
    return site_public(_site(session, site_id, services), services)


@router.get("/{site_id}/levels/{level_name}/nodes", response_model=NodesPublic,
            summary="Graph nodes of a level (camera poses + sampling scores)", responses=problems(400, 404, 422))
def list_nodes(site_id: SiteId, level_name: LevelName, session: SessionDep, services: ServicesDep,
               offset: Offset = 0,
               limit: Annotated[int, Query(ge=1, le=100_000, description="Page size (all nodes by default).")]
               = 100_000) -> NodesPublic:
    level = _level(_site(session, site_id, services), level_name)
    total = session.scalar(select(func.count()).select_from(Node).where(Node.level_pk == level.id)) or 0
    rows = session.scalars(select(Node).where(Node.level_pk == level.id).order_by(Node.node_index)
                           .offset(offset).limit(limit)).all()
    def node(n: Node) -> NodePublic:
        cam = Pose(position=Point(x=n.tx, y=n.ty, z=n.tz), orientation=Quaternion(x=n.qx, y=n.qy, z=n.qz, w=n.qw))
        return NodePublic(node_id=n.node_index, level_name=level_name, pose=cam, camera_pose=cam,
                          base_pose=Pose.model_validate(base_pose([n.tx, n.ty], n.yaw, level.elevation)),
                          yaw=n.yaw, scores={k: float(v) for k, v in (n.scores or {}).items()
                                             if isinstance(v, (int, float)) and math.isfinite(v)})

    data = [node(n) for n in rows]
    return NodesPublic(site_id=site_id, level_name=level_name, count=total, offset=offset, limit=limit, data=data)


@router.get("/{site_id}/levels/{level_name}/edges", response_model=EdgesPublic,
            summary="Graph edges of a level (traversed polylines)", responses=problems(400, 404, 422))
def list_edges(site_id: SiteId, level_name: LevelName, session: SessionDep, services: ServicesDep,
               offset: Offset = 0,
               limit: Annotated[int, Query(ge=1, le=100_000)] = 100_000) -> EdgesPublic:
    level = _level(_site(session, site_id, services), level_name)
    total = session.scalar(select(func.count()).select_from(Edge).where(Edge.level_pk == level.id)) or 0
    rows = session.scalars(select(Edge).where(Edge.level_pk == level.id).order_by(Edge.id)
                           .offset(offset).limit(limit)).all()
    data = [EdgePublic(u=e.u, v=e.v, length_m=e.length_m,
                       polyline=[Point(x=p[0], y=p[1], z=p[2]) for p in e.polyline]) for e in rows]
    return EdgesPublic(site_id=site_id, level_name=level_name, count=total, offset=offset, limit=limit, data=data)


@router.get("/{site_id}/levels/{level_name}/heatmap", summary="Similarity heatmap of a text over a level",
            response_model=HeatmapPublic, responses={
                **problems(400, 404, 422, 503),
                200: {"content": {"application/json": {}, "image/png": {}},
                      "description": "JSON grid, or a viridis PNG (north up; extent in X-Heatmap-Extent)"}})
def get_heatmap(site_id: SiteId, level_name: LevelName, services: ServicesDep,
                text: Annotated[str, Query(max_length=MAX_URL_TEXT, json_schema_extra={"pattern": r"\S"},
                                           description="Goal text (not blank: EMPTY_TEXT).")],
                height: Annotated[float | None, Query(ge=-MAX_HEIGHT_M, le=MAX_HEIGHT_M, allow_inf_nan=False,
                                                      description="Camera height z (m, |z| <= 10 km); default: "
                                                                  "median node z.")] = None,
                resolution: Annotated[float, Query(ge=0.05, le=100.0, description="Cell size (m).")] = 1.0,
                max_cells: Annotated[int | None, Query(ge=16, description="Cap on cells (<= server limit).")]
                = None,
                format: Annotated[Literal["json", "png"], Query()] = "json") -> Response | HeatmapPublic:
    if height is not None and not math.isfinite(height):
        raise ApiError("BAD_REQUEST", "height must be finite", errors=[{"pointer": "/query/height",
                                                                       "detail": "non-finite"}], status=400)
    entry, hm = services.engine.heatmap(site_id, level_name, text, height=height, resolution=resolution,
                                        max_cells=max_cells)
    sims = hm.sims
    if not np.all(np.isfinite(sims)):  # never NaN as `null` or "nan" in a header: refuse instead
        raise ApiError("BAD_REQUEST", f"the field gives no finite similarity at height {hm.height:g} m; choose a "
                                      f"height near the level's cameras", status=400,
                       errors=[{"pointer": "/query/height", "detail": "no finite similarity at this height"}])
    lo, hi = float(sims.min()), float(sims.max())
    if format == "png":
        r = float(hm.resolution)
        extent = (float(hm.xs[0]) - r / 2, float(hm.xs[-1]) + r / 2, float(hm.ys[0]) - r / 2, float(hm.ys[-1]) + r / 2)
        return Response(png_bytes(sims), media_type="image/png", headers={
            "X-Heatmap-Extent": ",".join(f"{v:.4f}" for v in extent),
            "X-Heatmap-Range": f"{lo:.6f},{hi:.6f}",
            "X-Heatmap-Resolution": f"{r:.4f}",
            "Cache-Control": "no-store"})
    return HeatmapPublic(site_id=site_id, level_name=level_name, encoder=entry.map.encoder_id,
                         height_m=float(hm.height), resolution_m=float(hm.resolution),
                         xs=[float(v) for v in hm.xs], ys=[float(v) for v in hm.ys],
                         sims=[[round(float(v), 6) for v in row] for row in sims], min=lo, max=hi,
                         map_version=entry.version, simulated=bool(entry.map.simulated))
