"""Shared OpenAPI fragments."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path

from ...errors import PROBLEM_JSON
from ...schemas import Problem


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: {"model": Problem, "description": "Problem details (RFC 9457)",
                "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
            for s in statuses}


PROBLEM_RESPONSES = problems(400, 404, 413, 415, 422, 503)


SiteId = Annotated[str, Path(min_length=1, max_length=128, description="Site id (1-128 characters).")]
LevelName = Annotated[str, Path(min_length=1, max_length=128, description="Level name (1-128 characters).")]
"""Path parameters: bounded like the names a map may have (``app.store.NAME_RE``), so no URL
beyond the HTTP server's 64 KiB request-line limit is documented as valid."""
