"""The viewer behind read keys: a signed link (``GET /v1/viewer-link``, with a read key) and the
page that turns it into a cookie (``GET /viewer?token=...``). See ``app.security``."""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import RedirectResponse
from pydantic import BaseModel

from ...errors import ApiError
from ...security import VIEWER_COOKIE, VIEWER_LINK_TTL_S, require_read, viewer_token, viewer_token_ok
from ..deps import ServicesDep
from .common import problems

router = APIRouter(tags=["health"])


class ViewerLink(BaseModel):
    url: str
    """Open this in a browser: it sets the viewer cookie and goes on to the viewer."""
    viewer_url: str | None
    """The viewer itself (None when it is not running)."""
    expires_at: datetime


@router.get("/v1/viewer-link", response_model=ViewerLink, responses=problems(401, 403),
            dependencies=[Depends(require_read)],
            summary="A signed link to the 3D viewer (needs a read key when LAMP_READ_KEYS is set)")
def viewer_link(request: Request, services: ServicesDep) -> ViewerLink:
    token, expires = viewer_token(services.settings)
    base = str(request.base_url).rstrip("/")
    return ViewerLink(url=f"{base}/viewer?token={token}", viewer_url=services.viewer_url(request.url.hostname),
                      expires_at=datetime.fromtimestamp(expires, tz=timezone.utc))


@router.get("/viewer", include_in_schema=False)
def open_viewer(request: Request, services: ServicesDep,
                token: Annotated[str, Query(max_length=200)] = "") -> RedirectResponse:
    """Check the link's token, set it as the ``lamp_viewer`` cookie (host-wide: the viewer's port
    receives it too) and redirect to the viewer."""
    settings = services.settings
    if settings.read_key_list and not viewer_token_ok(settings, token):
        raise ApiError("FORBIDDEN", "this viewer link is not valid or has expired: ask GET /v1/viewer-link for a "
                                    "new one")
    target = services.viewer_url(request.url.hostname)
    if target is None:
        raise ApiError("NOT_FOUND", f"the viewer is not running ({services.viewer_error or 'disabled'})")
    response = RedirectResponse(target, status_code=303)
    if settings.read_key_list:
        response.set_cookie(VIEWER_COOKIE, token, max_age=VIEWER_LINK_TTL_S, httponly=True, samesite="lax",
                            secure=request.url.scheme == "https")
    return response
