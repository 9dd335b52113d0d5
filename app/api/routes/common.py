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


BODY_SCHEMAS: dict[str, dict[str, Any]] = {}
"""Schemas of request bodies that routes read themselves (uploads), added to the document's
``components`` (``app.main``) so generated clients get one named model each."""


def body_schema(name: str, schema: dict[str, Any]) -> dict[str, str]:
    """Register ``schema`` as ``components.schemas[name]``; returns the ``$ref`` to it."""
    BODY_SCHEMAS[name] = {"title": name, **schema}
    return {"$ref": f"#/components/schemas/{name}"}


UPLOAD_BODY_REQUIRED = False
"""``requestBody.required`` of the uploads, whose bodies have several media types. The service
needs a body (none: 415 UNSUPPORTED_MEDIA_TYPE), but openapi-python-client 0.29.1 annotates a
required body of several media types ``| Unset`` without importing ``Unset`` (upstream issue
#1451): the generated module raises NameError on import before Python 3.14. Declared optional
until the generator is fixed (docs/api.md, "Generated clients")."""


def file_upload(name: str, what: str) -> dict[str, str]:
    """A ``multipart/form-data`` body of one required binary part, ``file``."""
    return body_schema(name, {"type": "object", "properties": {"file": {"type": "string", "format": "binary",
                                                                          "description": what}},
                              "required": ["file"]})


SiteId = Annotated[str, Path(min_length=1, max_length=128, description="Site id (1-128 characters).")]
LevelName = Annotated[str, Path(min_length=1, max_length=128, description="Level name (1-128 characters).")]
"""Path parameters: bounded like the names a map may have (``app.store.NAME_RE``), so no URL
beyond the HTTP server's 64 KiB request-line limit is documented as valid."""
