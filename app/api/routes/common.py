"""Shared OpenAPI fragments."""

from __future__ import annotations

from typing import Any

from ...errors import PROBLEM_JSON
from ...schemas import Problem


def problems(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: {"model": Problem, "description": "Problem details (RFC 9457)",
                "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
            for s in statuses}


PROBLEM_RESPONSES = problems(400, 404, 413, 422, 503)
