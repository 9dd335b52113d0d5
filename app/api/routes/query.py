"""``POST /v1/query`` (and the unversioned alias ``POST /query``)."""

from __future__ import annotations

from typing import Annotated, Any, Callable

import orjson

from fastapi import APIRouter, Body, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute

from lamp_core.ros import base_pose

from ...errors import ApiError
from ...logs import annotate
from ...security import limit_query
from ...schemas import QueryRequest, QueryResponse
from ..deps import ServicesDep
from .common import PROBLEM_RESPONSES

EXAMPLE_TEXT = {
    "site_id": "sim-small",
    "goal": {"text": "where can I wait for the bus"},
    "start": {"level_name": "L1", "position": {"x": 13.5, "y": 8.0, "z": 0.0}, "yaw": 0.0},
    "options": {"top_k": 3},
}
"""Placeholder example; replaced at run time by one that works on the served demo site."""


def query_examples(example: dict[str, Any] | None) -> dict[str, Any]:
    """Request examples (the served demo site's when known): the start as position + yaw, and as
    the PoseStamped a robot's ``map -> base_link`` transform gives."""
    ex = example or EXAMPLE_TEXT
    start = dict(ex["start"])
    pos = start.pop("position", {"x": 0.0, "y": 0.0, "z": 0.0})
    yaw = float(start.pop("yaw", 0.0))
    start.update(header={"frame_id": "map"},
                 pose=base_pose([pos["x"], pos["y"]], yaw, float(pos.get("z", 0.0))))
    return {
        "text_goal": {"summary": "Text goal, start as position + yaw", "value": ex},
        "text_goal_pose_stamped": {"summary": "Text goal, start as a geometry_msgs/PoseStamped (base_link, map)",
                                   "value": {**ex, "start": start, "options": {"top_k": 5, "nav_path_spacing_m": 1.0}}},
        "coarse_only": {"summary": "Coarse stage only (no pose refinement)",
                        "value": {**ex, "options": {"top_k": 3, "fine": False}}},
    }


def require_json(request: Request) -> None:
    """415 for a body that is not declared as JSON (``text/plain`` holding JSON included)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype and ctype != "application/json" and not ctype.endswith("+json"):
        raise ApiError("UNSUPPORTED_MEDIA_TYPE", f"Content-Type {ctype!r} is not accepted: send the query as "
                                                 f"application/json",
                       errors=[{"pointer": "", "detail": "Content-Type must be application/json"}])


class QueryRoute(APIRoute):
    """Counts requests rejected by schema validation as query outcomes too."""

    def get_route_handler(self) -> Callable:
        handler = super().get_route_handler()

        async def counted(request: Request) -> Response:
            try:
                require_json(request)
                return await handler(request)
            except RequestValidationError:
                services = getattr(request.app.state, "services", None)
                if services is not None:
                    services.metrics.outcome("BAD_REQUEST")
                raise

        return counted


router = APIRouter(tags=["query"], route_class=QueryRoute)

_DESCRIPTION = """
Find the pose that best matches a natural-language goal and plan a route to it.

**Coarse stage**: the language field is evaluated at every graph node (cached); the best
node is the coarse goal and the route from the node nearest the start is the shortest path
(Dijkstra) over the graph. **Fine stage**: candidate poses around that node are scored and
refined (`options.lambda_dist` weighs the distance penalty).

The start may be a `geometry_msgs/PoseStamped` (`header.frame_id` must be `map`), a `pose`, or
`position` + `yaw`. Every `pose` in the answer is a REP 103 `base_link` pose at the level's
ground height (what Nav2 takes); `camera_pose` is the optical pose the map scored; `nav_path`
is a ready `nav_msgs/Path` of via-points (`options.nav_path_spacing_m`). Every field:
docs/api.md. A start far from the graph is `START_OFF_MAP`.

The embedded demo site is **simulated**: its sensor is a simulated semantic camera, not
real images.
"""


def _answer(request_model: QueryRequest, services, request: Request) -> Response:
    """The answer, serialised once with orjson. ``response_model`` documents it but does not
    re-validate it at run time: FastAPI's validation of the plain dict into ``QueryResponse``
    objects cost ~8 of ~17 CPU-ms per query on the small demo (benchmarks/results/
    service_small.md). The dict is ``lamp_core.query.answer``'s, which tests check against
    ``QueryResponse`` (tests/app/test_query_contract.py, the schemathesis fuzz run)."""
    annotate(site=request_model.site_id, level_name=request_model.start.level_name,
             client_id=request_model.client_id)  # on this request's log lines and access line
    limit_query(request, request_model.client_id)  # LAMP_QUERY_RATE_LIMIT: 429 RATE_LIMITED + Retry-After
    body = orjson.dumps(services.engine.query(request_model, publish=True), option=orjson.OPT_SERIALIZE_NUMPY)
    return Response(body, media_type="application/json")


@router.post("/v1/query", response_model=QueryResponse, summary="Answer a language goal",
             description=_DESCRIPTION, responses=PROBLEM_RESPONSES, operation_id="query")
def post_query(body: Annotated[QueryRequest, Body(openapi_examples=query_examples(None))],
               services: ServicesDep, request: Request) -> Response:
    return _answer(body, services, request)


@router.post("/query", response_model=QueryResponse, summary="Alias of POST /v1/query",
             responses=PROBLEM_RESPONSES, operation_id="query_alias", include_in_schema=True)
def post_query_alias(body: Annotated[QueryRequest, Body(openapi_examples=query_examples(None))],
                     services: ServicesDep, request: Request) -> Response:
    return _answer(body, services, request)
