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
    serve = services.serve_readiness()  # None: one process
    return {"status": "ok", "ready": rd.ready, "state": rd.state, "detail": rd.detail,
            "serve_ready": rd.ready and (serve is None or serve["all_ready"]),
            "maps_loaded": len(services.registry), "viewer": services.viewer is not None,
            "batcher": services.engine.batcher.stats() if services.engine.batcher is not None else None,
            "torch_threads": services.torch_threads,
            "worker": {"slot": services.settings.worker_slot, "workers": services.settings.workers,
                       "ready_workers": None if serve is None else serve["ready_workers"],
                       "slots": None if serve is None else serve["slots"]},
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


@router.get("/readyz", summary="Readiness: maps loaded, on every worker of a multi-worker serve (503 with Retry-After, "
                               "state, stage and progress until then)",
            response_model=None, responses={503: {**problems(503)[503], "description": "Not ready (problem+json, code NOT_READY; "
                                                                  "`Retry-After` header)"}})
def readyz(request: Request, services: ServicesDep) -> dict | JSONResponse:
    rd = services.readiness
    if not rd.ready:
        # problem+json plus the start-up state: `state`, and while the demo builds its `stage`
        # (e.g. "building L1: training") and `progress` (fraction done, 0-1).
        report = rd.report()
        return _not_ready(request, report["state"], report["detail"], report["stage"], report["progress"], "5")
    # `lamp serve` with N workers: ready when every worker is (app.slots.serve_readiness); a worker
    # still loading would answer the queries the kernel hands it with 503.
    serve = services.serve_readiness()
    if serve is not None and not serve["all_ready"]:
        waiting = "; ".join(f"worker {s['slot']} ({'pid ' + str(s['pid']) if s['pid'] else 'no process'}): "
                            f"{s['state']}" for s in serve["slots"] if not s["ready"])
        return _not_ready(request, "waiting_for_workers", f"{serve['ready_workers']} of {serve['workers']} workers "
                          f"ready; waiting for {waiting}", None, None, "1", workers=serve)
    # A lost database stops swaps and listings, not queries (maps are in memory): reported here,
    # not a 503, so a database outage does not take every replica out of the load balancer.
    return {"status": "ready", "maps_loaded": len(services.registry),
            "load_failures": services.load_failures,
            "workers": None if serve is None else {"workers": serve["workers"], "ready_workers": serve["ready_workers"]},
            **replica_report(services.db, services.registry, services.sync)}


def _not_ready(request: Request, state: str, detail: str, stage, progress, retry_after: str, **extra) -> JSONResponse:
    body = problem_body(request, code="NOT_READY", status=503, detail=f"{state}: {detail}")
    body.update(state=state, stage=stage, progress=progress, **extra)
    return JSONResponse(body, status_code=503, headers={"Retry-After": retry_after}, media_type=PROBLEM_JSON)


@router.get("/metrics", summary="Prometheus metrics (a read key when LAMP_READ_KEYS is set)", response_class=Response,
            responses={200: {"content": {"text/plain": {}}}}, dependencies=[Depends(require_read)])
def metrics(services: ServicesDep) -> Response:
    body, ctype = services.metrics.render()
    return Response(body, media_type=ctype)
