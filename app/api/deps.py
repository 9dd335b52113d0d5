"""Route dependencies, as ``Annotated`` type aliases."""

from __future__ import annotations

import hmac
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from ..errors import ApiError, not_ready
from ..services import Services

_bearer = HTTPBearer(auto_error=False, description="An admin key from LAMP_ADMIN_KEYS (RFC 6750).")


def get_services(request: Request) -> Services:
    services = getattr(request.app.state, "services", None)
    if services is None:  # only before the lifespan has run
        raise not_ready("the service is starting", retry_after=2)
    return services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(services: ServicesDep) -> Iterator[Session]:
    with services.sessions() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_session)]


def require_admin(services: ServicesDep,
                  creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
                  request: Request) -> str:
    """Check ``Authorization: Bearer <key>``: 401 (with ``WWW-Authenticate``) when missing or not
    Bearer, 403 when the key is not configured."""
    challenge = 'Bearer realm="lamp-admin"'
    if creds is None:
        has_header = bool(request.headers.get("authorization"))
        raise ApiError("UNAUTHORIZED",
                       "this endpoint needs 'Authorization: Bearer <key>'" if not has_header
                       else "the Authorization header must use the Bearer scheme",
                       headers={"WWW-Authenticate": challenge if not has_header
                                else challenge + ', error="invalid_request"'})
    given = creds.credentials.encode()
    ok = False
    for key in services.settings.admin_key_list:
        ok |= hmac.compare_digest(given, key.encode())
    if not ok:
        why = ("no admin keys are configured (set LAMP_ADMIN_KEYS)" if not services.settings.admin_key_list
               else "the Bearer key is not valid")
        raise ApiError("FORBIDDEN", why)
    return creds.credentials


AdminDep = Annotated[str, Depends(require_admin)]
