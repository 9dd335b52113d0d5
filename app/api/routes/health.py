"""Health and metrics, outside ``/v1``; health checks are unauthenticated, ``/metrics`` takes a read
key when ``LAMP_READ_KEYS`` is set (``app.security``)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse

from ...errors import PROBLEM_JSON, problem_body
from ...security import require_read
from ...sharing import replica_report
from ..deps import ServicesDep
from .common import problems

router = APIRouter(tags=["health"])


@router.get("/livez", summary="Liveness: the process serves HTTP")
def livez() -> dict:
    return {"status": "alive"}


@router.get("/healthz", summary="Health: liveness plus the start-up state (always 200 while serving)")
def healthz(services: ServicesDep) -> dict:
    rd = services.readiness
    return {"status": "ok", "ready": rd.ready, "state": rd.state, "detail": rd.detail,
            "maps_loaded": len(services.registry), "viewer": services.viewer is not None,
            "batcher": services.engine.batcher.stats() if services.engine.batcher is not None else None,
            "torch_threads": services.torch_threads,
            "worker": {"slot": services.settings.worker_slot, "workers": services.settings.workers},
            "memory": {**services.registry.memory(), "process_rss_bytes": _rss_bytes()},
            **replica_report(services.db, services.registry, services.sync)}


def _rss_bytes() -> int | None:
    """This process's resident set size (``VmRSS``), or None where /proc has none."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


@router.get("/readyz", summary="Readiness: maps loaded (503 with Retry-After, state, stage and progress until then)",
            response_model=None, responses={503: {**problems(503)[503], "description": "Not ready (problem+json, code NOT_READY; "
                                                                  "`Retry-After` header)"}})
def readyz(request: Request, services: ServicesDep) -> dict | JSONResponse:
    rd = services.readiness
    if not rd.ready:
        # problem+json plus the start-up state: `state`, and while the demo builds its `stage`
        # (e.g. "building L1: training") and `progress` (fraction done, 0-1).
        report = rd.report()
        body = problem_body(request, code="NOT_READY", status=503, detail=f"{report['state']}: {report['detail']}")
        body.update(state=report["state"], stage=report["stage"], progress=report["progress"])
        return JSONResponse(body, status_code=503, headers={"Retry-After": "5"}, media_type=PROBLEM_JSON)
    # A lost database stops swaps and listings, not queries (maps are in memory): reported here,
    # not a 503, so a database outage does not take every replica out of the load balancer.
    return {"status": "ready", "maps_loaded": len(services.registry),
            "load_failures": services.load_failures,
            **replica_report(services.db, services.registry, services.sync)}


@router.get("/metrics", summary="Prometheus metrics (a read key when LAMP_READ_KEYS is set)", response_class=Response,
            responses={200: {"content": {"text/plain": {}}}}, dependencies=[Depends(require_read)])
def metrics(services: ServicesDep) -> Response:
    body, ctype = services.metrics.render()
    return Response(body, media_type=ctype)
