"""Operations routes, open to all: liveness (/healthz), readiness (/readyz) and Prometheus metrics (/metrics)."""

from fastapi import APIRouter, Request, Response
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.api.deps import SchedulerDep, StoreDep
from services.api.schemas import Readiness

router = APIRouter(tags=["ops"])


@router.get("/healthz")
def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"model": Readiness, "description": "not ready: `checks` says what is not"}})
def readyz(request: Request, response: Response, store: StoreDep, scheduler: SchedulerDep) -> dict:
    # lazy: keeps start-up fast
    import ray

    checks = {"started": bool(request.app.state.ready), "ray": ray.is_initialized(), "scheduler": scheduler.running}
    try:
        store.ping()
        checks["database"] = True
    except Exception:  # noqa: BLE001
        checks["database"] = False
    ok = all(checks.values())
    response.status_code = 200 if ok else 503
    return {"status": "ready" if ok else "not ready", "checks": checks}


@router.get("/metrics", response_class=PlainTextResponse)
def prometheus(request: Request) -> PlainTextResponse:
    return PlainTextResponse(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
