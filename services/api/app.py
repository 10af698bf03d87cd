"""The app factory: ``create_app(settings)`` builds the services and puts them on ``app.state``, and
wires the lifespan (Ray, job manager, scheduler), the body-size and metrics middleware, the
exception handlers (one for every domain error, ``services.errors.ServiceError``) and one router
per resource."""

import contextlib
import html
import logging
import signal
import time
from pathlib import Path

from fastapi import FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi_offline import FastAPIOffline
from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import GaugeMetricFamily
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path

from services.api import routes
from services.api.deps import credentials_of, dataset_not_written_by, error_detail, scope_of, submit_admitted, unparsable_because
from services.api.routes.evaluations import evaluation_params
from services.api.schemas import EvaluationRequest
from services.catalog import Catalog
from services.errors import Busy, ServiceError
from services.jobs import JobManager
from services.limits import inference_slots
from services.schedules import Scheduler
from services.sessions import Sessions
from services.settings import Settings
from services.store import Store

log = logging.getLogger(__name__)


class _Metrics:
    def __init__(self, app_state):
        self.registry = CollectorRegistry()
        self.latency = Histogram("corridor_http_request_duration_seconds", "request latency", ["method", "route", "status"],
                                 registry=self.registry, buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1, 5))

        class _State:
            def collect(self_inner):
                jobs = GaugeMetricFamily("corridor_jobs", "jobs by kind and state", labels=["kind", "state"])
                for (kind, state), n in app_state.store.job_counts().items():
                    jobs.add_metric([kind, state], n)
                yield jobs
                sessions = GaugeMetricFamily("corridor_sessions_open", "open inference sessions")
                sessions.add_metric([], len(app_state.sessions))
                yield sessions
                batching = GaugeMetricFamily("corridor_inference_batches", "micro-batched forward passes: batches run, "
                                             "requests in them, the largest batch, requests waiting", labels=["what"])
                for what, n in app_state.sessions.batching_counts().items():
                    batching.add_metric([what], n)
                yield batching

        self.registry.register(_State())


class _Guard:
    """ASGI middleware: the API's bearer token and the request-body size limit, both checked before
    the body is read (401, then 413: a client without a token learns nothing about its body), and
    latency metrics. Which scope a route needs stays the route's (``deps.Read``, ``deps.WriteCaller``)."""

    def __init__(self, app, max_body: int, metrics: _Metrics, tokens: dict[str, str]):
        self.app, self.max_body, self.metrics, self.tokens = app, max_body, metrics, tokens

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = {"code": 500}
        headers = dict(scope["headers"])
        if scope["path"].startswith("/v1/"):
            try:
                scope_of(self.tokens, credentials_of(headers.get(b"authorization", b"").decode("latin-1")))
            except HTTPException as exc:
                await JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)(scope, receive, send)
                return self._observe(scope, exc.status_code, start)
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body):
            response = JSONResponse({"detail": _BodyTooLarge(self.max_body).detail}, status_code=413)
            await response(scope, receive, send)
            return self._observe(scope, 413, start)
        seen = {"n": 0}

        async def limited_receive():
            message = await receive()
            if message["type"] == "http.request":
                seen["n"] += len(message.get("body", b""))
                if seen["n"] > self.max_body:
                    raise _BodyTooLarge(self.max_body)
            return message

        async def tracking_send(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        await self.app(scope, limited_receive, tracking_send)  # _BodyTooLarge becomes FastAPI's 413 response
        self._observe(scope, status["code"], start)

    def _observe(self, scope, code: int, start: float) -> None:
        route = scope.get("route")
        path = getattr(route, "path", "unmatched")
        self.metrics.latency.labels(scope["method"], path, str(code)).observe(time.perf_counter() - start)


class _BodyTooLarge(HTTPException):
    """Raised while a body is read; an HTTPException, so FastAPI's body parsing passes it on as 413."""

    def __init__(self, limit: int):
        super().__init__(413, f"request body larger than {limit} bytes (settings: max_body_bytes)")


_UNPARSABLE_BODY = "There was an error parsing the body"  # FastAPI's 400 for a JSON body it cannot decode (not UTF-8)


async def _http_error(request: Request, exc: StarletteHTTPException):
    """FastAPI's own handler, with two corrections. A 405's ``Allow`` lists every method of the path
    (Starlette names only those of the first route that matched: the GET of a path that also takes
    POST, say). A body Python's parser gives up on (not UTF-8, nested too deeply, an integer of
    thousands of digits) is invalid JSON like any other: 422 ``json_invalid`` saying which, as
    FastAPI answers a syntax error, not an undocumented 400."""
    if exc.status_code == 405:
        methods = {m.upper() for template, ops in request.app.openapi()["paths"].items()
                   if compile_path(template)[0].match(request.url.path) for m in ops}
        if methods:
            methods |= {"HEAD"} if "GET" in methods else set()
            exc = StarletteHTTPException(405, exc.detail, headers={**(exc.headers or {}), "Allow": ", ".join(sorted(methods))})
    if exc.status_code == 400 and exc.detail == _UNPARSABLE_BODY:
        return JSONResponse({"detail": [{"loc": ["body"], "msg": unparsable_because(exc.__cause__),
                                         "type": "json_invalid"}]}, status_code=422)
    if exc.status_code == 404 and "text/html" in request.headers.get("accept", "") and not request.url.path.startswith("/v1/"):
        return _not_found_page(request.url.path)
    return await http_exception_handler(request, exc)


def _not_found_page(path: str) -> HTMLResponse:
    """A browser that asks for a page that is not there gets a page that says so (the API's JSON
    404 stays for every other client)."""
    body = (f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>not found: corridor</title>'
            f'<link rel="icon" href="/favicon.ico" type="image/svg+xml"></head>'
            f'<body style="font: 14px system-ui, sans-serif; margin: 24px"><h1>There is no page {html.escape(path)}</h1>'
            f'<p>The dashboard is at <a href="/ui">/ui</a>, the API documentation at <a href="/docs">/docs</a> '
            f'and <a href="/redoc">/redoc</a>.</p></body></html>')
    return HTMLResponse(body, status_code=404)


async def _service_error(request: Request, exc: ServiceError):
    """Every domain error: its kind's status; the detail is the message, or the list naming where
    when the error names a request field (and always for 422: a 422's detail is a list)."""
    retry_after = getattr(exc, "retry_after", None)
    return JSONResponse({"detail": error_detail(exc)}, status_code=exc.status,
                        headers={"Retry-After": str(retry_after)} if retry_after is not None else None)


def _is_json(content_type: str) -> bool:
    media = content_type.split(";")[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


async def _validation_error(request: Request, exc: RequestValidationError):
    """422 naming each field, with two corrections. A JSON body sent as another content type (``curl
    -d`` sends form data) is not parsed by FastAPI, which then reports a valid object as "not a
    dictionary": that is a 415 saying which content type the route takes. A model validator's
    message loses pydantic's "Value error, " prefix, so it reads as every other message."""
    route = request.scope.get("route")
    content_type = request.headers.get("content-type", "")
    if getattr(route, "body_field", None) is not None and not _is_json(content_type) and any(
            tuple(e.get("loc", ())) == ("body",) and e.get("type") != "missing" for e in exc.errors()):
        got = f"'{content_type}'" if content_type else "none"
        return JSONResponse({"detail": f"content-type must be application/json (got {got})"}, status_code=415)
    detail = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", "").removeprefix("Value error, "), "type": e.get("type", "")}
              for e in exc.errors()]
    return JSONResponse({"detail": detail}, status_code=422)


def _openapi_with_settings(app: FastAPI, settings: Settings) -> None:
    """The generated document, with the request bounds that come from settings written into it (the
    server refuses beyond them, 422, so the schema says where they are), and with links from each
    creating POST to the routes of what it created (the ``id`` of its response is their path id)."""
    generate = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            doc = generate()
            paths, schemas = doc["paths"], doc["components"]["schemas"]
            for collection, param in (("rollouts", "job_id"), ("trainings", "job_id"), ("evaluations", "job_id"),
                                      ("schedules", "schedule_id"), ("sessions", "session_id")):
                created = next(r for s, r in paths[f"/v1/{collection}"]["post"]["responses"].items() if s.startswith("2"))
                created["links"] = {op["operationId"]: {"operationId": op["operationId"], "parameters": {param: "$response.body#/id"}}
                                    for path, ops in paths.items() if path.startswith(f"/v1/{collection}/{{{param}}}")
                                    for op in ops.values()}
            rollout = schemas["RolloutRequest"]["properties"]
            rollout["steps"]["maximum"] = settings.max_rollout_steps
            rollout["workers"]["maximum"] = settings.max_rollout_workers
            rollout["envs_per_worker"]["maximum"] = min(rollout["envs_per_worker"].get("maximum", 64), settings.max_envs_per_request)
            rollout["envs_per_worker"]["description"] = (f"environments per worker; workers x envs_per_worker at most "
                                                         f"{settings.max_envs_per_request} (settings: max_envs_per_request)")
            for name in ("EvaluationRequest", "ScheduleRequest"):
                schemas[name]["properties"]["episodes"]["maximum"] = settings.max_eval_episodes
            interval = next(s for s in schemas["ScheduleRequest"]["properties"]["interval_s"]["anyOf"] if s.get("type") == "number")
            interval.pop("exclusiveMinimum", None)
            interval["minimum"] = settings.min_schedule_interval_s
        return app.openapi_schema

    app.openapi = openapi


def recover_dataset(store: Store, job: dict) -> None:
    """A rollout whose coordinator is gone: commit its closed shards, drop half-written ones."""
    # lazy: keeps start-up fast
    from datasets import DatasetError
    from datasets.writer import DatasetWriter

    out = Path(job["params"]["out"])
    if "recovered_shards" in (job["progress"] or {}) or not (out / "manifest.json").is_file():
        return
    if (not_its := dataset_not_written_by(store, job)) is not None:  # nothing of it to recover, nor to count
        log.info("rollout %s: no recovery: %s", job["id"], not_its)
        return
    try:
        writer, adopted = DatasetWriter.recover(out)
    except DatasetError as exc:
        log.error("dataset %s could not be recovered: %s", out.name, exc)
        return
    shards = writer.manifest.shards
    store.update_job(job["id"], progress={**(job["progress"] or {}), "steps": sum(e.steps for e in shards),
                                          "episodes": sum(e.episodes for e in shards), "shards": len(shards),
                                          "recovered_shards": len(adopted)})
    log.warning("dataset %s: recovered, %d closed shard(s) committed", out.name, len(adopted))


def resume_trainings(store: Store, catalog: Catalog, jobs: JobManager) -> None:
    """Trainings a server shutdown interrupted continue from their checkpoint in a new job (same
    name, same request); one with no checkpoint frees its name."""
    for job in store.jobs("training", state="interrupted", limit=10_000):
        if (job["progress"] or {}).get("resumed_by") or (job["progress"] or {}).get("released"):
            continue
        name = job["params"]["name"]
        if name in catalog.dt_names():
            continue  # registered after all
        if (catalog.models_dir / name / "model.pt").is_file():
            # not through the queue's admission: each was admitted once, and the queue empties at a restart
            new_id = jobs.submit("training", {**job["params"], "resume": True, "resumes": job["id"]}, owner=job["owner"])
            store.update_job(job["id"], progress={**(job["progress"] or {}), "resumed_by": new_id})
            log.warning("training %s (%s) was interrupted: resumed from its checkpoint as job %s", job["id"], name, new_id)
        else:
            catalog.release_run(name)
            store.update_job(job["id"], progress={**(job["progress"] or {}), "released": True})


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI):
    import torch

    from workers.rollout import ensure_ray

    settings, store = app.state.settings, app.state.store
    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    for job in store.mark_interrupted():
        log.warning("job %s (%s) of a previous server run marked interrupted", job["id"], job["kind"])
    for job in store.jobs("rollout", state="interrupted", limit=10_000):
        recover_dataset(store, job)  # its writers died with that server
    resume_trainings(store, app.state.catalog, app.state.jobs)
    previous = signal.getsignal(signal.SIGTERM)  # ray.init replaces it with sys.exit; uvicorn's shuts down gracefully
    ray_started = ensure_ray(settings.ray_address)
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)
    app.state.jobs.start()
    app.state.scheduler.start()
    app.state.scheduler.every(max(1.0, min(settings.session_ttl_s / 4, 30.0)), app.state.sessions.expire, "expire-sessions")
    app.state.ready = True
    try:
        yield
    finally:
        app.state.ready = False
        app.state.scheduler.shutdown()
        app.state.sessions.close_all()
        app.state.jobs.close()
        if ray_started:
            import ray

            ray.shutdown()


def create_app(settings: Settings) -> FastAPI:
    # FastAPIOffline: a FastAPI whose /docs and /redoc load Swagger UI and ReDoc from the package (no CDN)
    app = FastAPIOffline(title="corridor", version="1", lifespan=lifespan, favicon_url="/favicon.ico",
                         description="Rollout, training and evaluation jobs, evaluation schedules and action inference for Deadly Corridor.")
    store = Store(settings.database_path())
    catalog = Catalog(settings.home, settings.policy_registry)

    def actor_options(kind: str, params: dict) -> dict:
        return {"num_gpus": settings.training_gpus} if kind == "training" and settings.training_gpus else {}

    def on_success(job: dict, result: dict) -> None:
        if job["kind"] == "training":  # the model is listed before its job says succeeded
            req = job["params"]["request"]
            catalog.register_run(job["params"]["name"], variant=req["variant"], pe=req["pe"], preset=req["preset"],
                                 seed=req["seed"], dataset=req["dataset"], config=result.get("config"), job=job["id"])

    def on_finished(job: dict, result: dict) -> None:
        if job["kind"] == "rollout" and any(why in (job["error"] or "") for why in ("process died", "process was stopped")):
            time.sleep(1.0)  # Ray takes the dead coordinator's worker actors down with it
            recover_dataset(store, job)
        if job["kind"] == "training" and job["state"] in ("failed", "cancelled") and catalog.release_run(job["params"]["name"]):
            log.info("training %s %s: model name %r free again", job["id"], job["state"], job["params"]["name"])

    jobs = JobManager(store, max_running=settings.max_running_jobs, poll_s=settings.job_poll_s, home=settings.home,
                      cancel_grace_s=settings.job_cancel_grace_s,
                      actor_options=actor_options, on_finished=on_finished, on_success=on_success)
    from hardware import native_cpu_bf16  # lazy: imports torch

    sessions = Sessions(catalog, store, ttl_s=settings.session_ttl_s, max_sessions=settings.max_sessions,
                        max_sessions_per_token=settings.max_sessions_per_token, bf16=native_cpu_bf16()[0],
                        batch_wait_s=settings.batch_wait_ms / 1000,
                        batch_slots=inference_slots(settings.torch_threads))

    def fire(schedule: dict, slot: float):
        spec = schedule["spec"]
        model = spec.get("model") or catalog.latest(spec["latest_variant"])
        if model is None:
            return None, None, f"skipped: no trained {spec['latest_variant']} model yet"
        params = evaluation_params(settings, catalog, EvaluationRequest(model=model, episodes=spec["episodes"],
                                                                        target_rtg=spec["target_rtg"], seed=spec["seed"]))
        try:  # the queue's one admission rule, as for a request
            return submit_admitted(jobs, store, settings, "evaluation", params, schedule_id=schedule["id"],
                                   owner=schedule["owner"]), model, None
        except Busy:
            return None, model, "skipped: the job queue was full"

    scheduler = Scheduler(store, fire)
    metrics = _Metrics(type("S", (), {"store": store, "sessions": sessions}))
    app.state.store, app.state.catalog, app.state.jobs, app.state.scheduler, app.state.sessions = store, catalog, jobs, scheduler, sessions
    app.state.settings, app.state.metrics, app.state.ready = settings, metrics, False
    app.add_middleware(_Guard, max_body=settings.max_body_bytes, metrics=metrics, tokens=settings.tokens)

    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)

    app.include_router(routes.inference.router)  # first: a playing client's steps are the most frequent requests (routes match in order)
    app.include_router(routes.ops.router)
    app.include_router(routes.rollouts.router)
    app.include_router(routes.datasets.router)
    app.include_router(routes.trainings.router)
    app.include_router(routes.models.router)
    app.include_router(routes.evaluations.router)
    app.include_router(routes.schedules.router)
    app.include_router(routes.analyses.router)
    app.include_router(routes.media.router)
    app.include_router(routes.ui.router)
    _openapi_with_settings(app, settings)
    return app
