"""The corridor REST API (FastAPI), versioned under ``/v1``; OpenAPI docs at ``/docs``.

``create_app(settings)`` builds everything from one ``Settings``: the SQLite store, the catalog
of datasets and models, the Ray-backed job manager, the evaluation scheduler and the inference
sessions. Routes validate at the edge (pydantic models, name patterns, registry look-ups) and
turn every known bad input into a 4xx that names the field and what is expected.

Scopes: a ``read`` token may GET and run inference (sessions, /v1/act); a ``write`` token may
also submit and cancel jobs and manage schedules. /healthz, /readyz and /metrics are open.
"""


import base64
import binascii
import contextlib
import logging
import secrets
import signal
import threading
import time
from pathlib import Path as Path_
from typing import Annotated, Any, Callable, Literal, Optional, Union

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Path, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, model_validator

from datasets.schema import ACTION_NVEC, OBS_SHAPE
from services.catalog import NAME_PATTERN, Catalog
from services.jobs import JobManager
from services.schedules import Scheduler, parse_cron
from services.sessions import FRAME_BYTES, SessionError, Sessions, action_json, decode_frame
from services.settings import Settings
from services.store import ACTIVE, JOB_STATES, Store

log = logging.getLogger(__name__)

Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=64, description="1-64 of [a-z0-9_-], starting with a letter or digit")]
Variant = Literal["baseline", "mat", "msat"]
PE = Literal["standard", "none", "action-fourier"]
Preset = Literal["tiny", "cpu", "thesis"]
Finite = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]
Target = Union[Finite, Literal["auto"]]
Seed = Annotated[int, Field(ge=0, le=2**31 - 1)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RolloutRequest(Strict):
    dataset: Name = Field(description="name of the dataset to create")
    policy: str = Field("deadly-corridor-appo", max_length=64, description="an exported APPO policy or 'random'")
    steps: int = Field(ge=1, description="whole-episode steps to commit at least")
    workers: int = Field(2, ge=0, description="Ray rollout actors (0: one worker inside the job)")
    envs_per_worker: int = Field(4, ge=1, le=64)
    seed: Seed = 0
    greedy: bool = False
    temperature: float = Field(1.0, gt=0, le=100)
    epsilon: float = Field(0.0, ge=0, le=1)
    episode_epsilons: list[Annotated[float, Field(ge=0, le=1)]] = Field(
        default_factory=list, max_length=16, description="each episode draws its epsilon from these (exclusive with epsilon)")
    codec: Literal["zstd", "lz4", "gzip", "none"] = "zstd"
    shard_steps: int = Field(20_000, ge=16, le=1_000_000, description="a worker starts a new shard after this many steps")


class TrainingRequest(Strict):
    dataset: Name
    variant: Variant = "msat"
    pe: PE = "standard"
    preset: Preset = "cpu"
    seed: Seed = 0
    name: Optional[Name] = Field(None, description="model name (default: <variant>-<pe>-<random>)")
    overrides: dict[str, Union[bool, int, float, str]] = Field(default_factory=dict, description="any TrainConfig/ModelConfig field")


class EvaluationRequest(Strict):
    model: Name
    episodes: int = Field(10, ge=1)
    target_rtg: Target = "auto"
    seed: Seed = 0
    greedy: bool = False


class ScheduleRequest(Strict):
    model: Optional[Name] = Field(None, description="a model name; or give latest_variant")
    latest_variant: Optional[Variant] = Field(None, description="evaluate the newest Decision Transformer of this variant")
    cron: Optional[str] = Field(None, max_length=100, description="5-field crontab, UTC; or give interval_s")
    interval_s: Optional[float] = Field(None, gt=0, le=366 * 86400)
    episodes: int = Field(10, ge=1)
    target_rtg: Target = "auto"
    seed: Seed = 0

    @model_validator(mode="after")
    def _one_of_each(self):
        if (self.model is None) == (self.latest_variant is None):
            raise ValueError("give exactly one of model and latest_variant")
        if (self.cron is None) == (self.interval_s is None):
            raise ValueError("give exactly one of cron and interval_s")
        return self


class SessionRequest(Strict):
    model: Name
    target_rtg: Target = "auto"
    greedy: bool = False
    seed: Seed = 0


class StepRequest(Strict):
    frame: str = Field(description=f"base64 of {FRAME_BYTES} bytes: uint8 {'x'.join(map(str, OBS_SHAPE))} CHW")
    reward: float = Field(0.0, description="scaled reward of the previous action (ignored on the first step)", allow_inf_nan=False,
                          ge=-1e4, le=1e4)


class ActRequest(Strict):
    model: Name
    frames: list[str] = Field(min_length=1, max_length=200, description="base64 frames, oldest first")
    actions: list[list[int]] = Field(default_factory=list, description="the actions taken after each frame but the last")
    rewards: list[Finite] = Field(default_factory=list, description="the reward of each of those actions")
    target_rtg: Target = "auto"
    timestep: int = Field(0, ge=0, le=100_000, description="episode step of the first frame")
    greedy: bool = True


def _error(status: int, field: str | None, message: str) -> HTTPException:
    if field is None:
        return HTTPException(status, message)
    return HTTPException(status, [{"loc": ["body", field], "msg": message, "type": "value_error"}])


def _msg(exc: BaseException) -> str:
    return exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)


class _Metrics:
    def __init__(self, app_state):
        from prometheus_client import CollectorRegistry, Histogram
        from prometheus_client.core import GaugeMetricFamily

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

        self.registry.register(_State())


class _Guard:
    """ASGI middleware: request-body size limit (413 before the body is read) and latency metrics."""

    def __init__(self, app, max_body: int, metrics: _Metrics):
        self.app, self.max_body, self.metrics = app, max_body, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = {"code": 500}
        length = dict(scope["headers"]).get(b"content-length")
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


def create_app(settings: Settings) -> FastAPI:
    state: dict[str, Any] = {}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        import torch

        from workers.rollout import ensure_ray

        if settings.torch_threads:
            torch.set_num_threads(settings.torch_threads)
        store = app.state.store
        for job in store.mark_interrupted():
            log.warning("job %s (%s) of a previous server run marked interrupted", job["id"], job["kind"])
        for job in store.jobs("rollout", state="interrupted", limit=10_000):
            recover_dataset(job)  # its writers died with that server
        previous = signal.getsignal(signal.SIGTERM)  # ray.init replaces it with sys.exit; uvicorn's shuts down gracefully
        state["ray_started"] = ensure_ray(settings.ray_address)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        app.state.jobs.start()
        app.state.scheduler.start()
        app.state.scheduler.every(max(1.0, min(settings.session_ttl_s / 4, 30.0)), app.state.sessions.expire, "expire-sessions")
        state["ready"] = True
        try:
            yield
        finally:
            state["ready"] = False
            app.state.scheduler.shutdown()
            app.state.sessions.close_all()
            app.state.jobs.close()
            if state.get("ray_started"):
                import ray

                ray.shutdown()

    app = FastAPI(title="corridor", version="1", lifespan=lifespan,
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

    def recover_dataset(job: dict) -> None:
        """A rollout whose coordinator is gone: commit its closed shards, drop half-written ones."""
        from datasets import DatasetError
        from datasets.writer import DatasetWriter

        out = Path_(job["params"]["out"])
        if "recovered_shards" in (job["progress"] or {}) or not (out / "manifest.json").is_file():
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

    def on_finished(job: dict, result: dict) -> None:
        if job["kind"] == "rollout" and job["state"] == "failed" and "process died" in (job["error"] or ""):
            time.sleep(1.0)  # Ray takes the dead coordinator's worker actors down with it
            recover_dataset(job)

    jobs = JobManager(store, max_running=settings.max_running_jobs, poll_s=settings.job_poll_s,
                      actor_options=actor_options, on_finished=on_finished, on_success=on_success)
    sessions = Sessions(catalog, store, ttl_s=settings.session_ttl_s, max_sessions=settings.max_sessions)

    def fire(schedule: dict, slot: float):
        spec = schedule["spec"]
        model = spec.get("model") or catalog.latest(spec["latest_variant"])
        if model is None:
            return None, None, f"skipped: no trained {spec['latest_variant']} model yet"
        if store.count_active() >= settings.max_running_jobs + settings.max_queued_jobs:
            return None, model, "skipped: the job queue was full"
        params = _evaluation_params(EvaluationRequest(model=model, episodes=spec["episodes"], target_rtg=spec["target_rtg"],
                                                      seed=spec["seed"]))
        return jobs.submit("evaluation", params, schedule_id=schedule["id"]), model, None

    scheduler = Scheduler(store, fire)
    metrics = _Metrics(type("S", (), {"store": store, "sessions": sessions}))
    app.state.store, app.state.catalog, app.state.jobs, app.state.scheduler, app.state.sessions = store, catalog, jobs, scheduler, sessions
    app.state.settings = settings
    app.add_middleware(_Guard, max_body=settings.max_body_bytes, metrics=metrics)

    # --- auth ------------------------------------------------------------------------------------
    bearer = HTTPBearer(auto_error=False, description="a token from settings (CORRIDOR_TOKENS)")
    tokens = dict(settings.tokens)

    def scope_of(credentials: Optional[HTTPAuthorizationCredentials]) -> str:
        if credentials is None or credentials.scheme.lower() != "bearer":
            raise HTTPException(401, "missing bearer token: send 'Authorization: Bearer <token>'", headers={"WWW-Authenticate": "Bearer"})
        for token, scope in tokens.items():
            if secrets.compare_digest(token.encode(), credentials.credentials.encode()):
                return scope
        raise HTTPException(401, "unknown bearer token", headers={"WWW-Authenticate": "Bearer"})

    def read_scope(credentials: Annotated[Optional[HTTPAuthorizationCredentials], Depends(bearer)]) -> str:
        return scope_of(credentials)

    def write_scope(credentials: Annotated[Optional[HTTPAuthorizationCredentials], Depends(bearer)]) -> str:
        scope = scope_of(credentials)
        if scope != "write":
            raise HTTPException(403, f"this token has scope '{scope}'; this route needs scope 'write'")
        return scope

    Read = [Depends(read_scope)]
    Write = [Depends(write_scope)]
    JobId = Annotated[str, Path(pattern=r"^[0-9a-f]{16}$", description="a job id")]

    @app.exception_handler(SessionError)
    async def _session_error(request: Request, exc: SessionError):
        return JSONResponse({"detail": str(exc)}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        detail = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in exc.errors()]
        return JSONResponse({"detail": detail}, status_code=422)

    submitting = threading.Lock()  # a name check and the submit that reserves the name happen together

    def active_names(kind: str, key: str) -> set[str]:
        return {j["params"]["request"][key] for state in ACTIVE for j in store.jobs(kind, state=state, limit=10_000)}

    def admit() -> None:
        if store.count_active() >= settings.max_running_jobs + settings.max_queued_jobs:
            raise HTTPException(429, f"the job queue is full ({settings.max_queued_jobs} waiting); try again later")

    def submit_named(kind: str, params: dict, field: str, what: str, taken: Callable[[], bool]) -> str:
        """Check a name, admit and submit under one lock, so two requests cannot take the same name."""
        with submitting:
            if taken():
                raise _error(409, field, f"{what} already exists; choose another name")
            admit()
            return jobs.submit(kind, params)

    def job_view(job: dict | None, kind: str) -> dict:
        if job is None:
            raise HTTPException(404, f"no {kind} job with that id")
        return {"id": job["id"], "kind": job["kind"], "state": job["state"], "request": job["params"]["request"],
                "progress": job["progress"], "result": job["result"], "error": job["error"], "schedule_id": job["schedule_id"],
                "created": job["created"], "started": job["started"], "finished": job["finished"]}

    def rollout_view(job: dict | None) -> dict:
        view = job_view(job, "rollout")
        done = view["result"] or view["progress"] or {}
        view.update(steps=done.get("steps", 0), episodes=done.get("episodes", 0), mean_return=done.get("mean_return"),
                    dataset=view["request"]["dataset"])
        return view

    # --- ops --------------------------------------------------------------------------------------
    @app.get("/healthz", tags=["ops"])
    def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/readyz", tags=["ops"])
    def readyz(response: Response) -> dict:
        import ray

        checks = {"started": bool(state.get("ready")), "ray": ray.is_initialized(), "scheduler": scheduler.running}
        try:
            store.ping()
            checks["database"] = True
        except Exception:  # noqa: BLE001
            checks["database"] = False
        ok = all(checks.values())
        response.status_code = 200 if ok else 503
        return {"status": "ready" if ok else "not ready", "checks": checks}

    @app.get("/metrics", tags=["ops"], response_class=PlainTextResponse)
    def prometheus() -> PlainTextResponse:
        from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

        return PlainTextResponse(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    # --- rollouts ---------------------------------------------------------------------------------
    @app.post("/v1/rollouts", status_code=202, dependencies=Write, tags=["rollouts"])
    def create_rollout(req: RolloutRequest) -> dict:
        if req.steps > settings.max_rollout_steps:
            raise _error(422, "steps", f"at most {settings.max_rollout_steps} steps (settings: max_rollout_steps)")
        if req.workers > settings.max_rollout_workers:
            raise _error(422, "workers", f"at most {settings.max_rollout_workers} workers (settings: max_rollout_workers)")
        if req.episode_epsilons and req.epsilon:
            raise _error(422, "episode_epsilons", "give epsilon or episode_epsilons, not both")
        if req.policy != "random" and req.policy not in catalog.registry.names():
            raise _error(422, "policy", f"unknown policy {req.policy!r}; choose one of {', '.join(catalog.registry.names() + ['random'])}")
        out = catalog.dataset_path(req.dataset, exists=False)
        params = {"request": req.model_dump(), **req.model_dump(), "out": str(out), "ray_address": settings.ray_address,
                  "registry": str(catalog.registry.root)}
        job_id = submit_named("rollout", params, "dataset", f"dataset {req.dataset!r}",
                              lambda: out.exists() or req.dataset in active_names("rollout", "dataset"))
        return rollout_view(store.job(job_id))

    # --- datasets ---------------------------------------------------------------------------------
    @app.get("/v1/datasets", dependencies=Read, tags=["datasets"])
    def list_datasets() -> list[dict]:
        from datasets import DatasetError

        out = []
        for name in catalog.dataset_names():
            try:
                s = catalog.dataset_summary(name)
                out.append({"name": name, "episodes": s["episodes"], "steps": s["steps"], "return": s["return"]})
            except DatasetError as exc:
                out.append({"name": name, "error": str(exc)})
        return out

    @app.get("/v1/datasets/{name}", dependencies=Read, tags=["datasets"])
    def get_dataset(name: Annotated[str, Path(pattern=NAME_PATTERN)]) -> dict:
        from datasets import DatasetError

        try:
            return catalog.dataset_summary(name)
        except KeyError as exc:
            raise HTTPException(404, _msg(exc)) from None
        except DatasetError as exc:
            raise HTTPException(409, f"dataset {name!r} cannot be read: {exc}") from None

    # --- trainings --------------------------------------------------------------------------------
    @app.post("/v1/trainings", status_code=202, dependencies=Write, tags=["trainings"])
    def create_training(req: TrainingRequest) -> dict:
        from training.config import preset_config
        from training.train import config_to_json

        try:
            data = catalog.dataset_path(req.dataset)
        except KeyError as exc:
            raise _error(422, "dataset", _msg(exc)) from None
        try:
            _check_override_types(req.overrides, config_to_json(preset_config(req.preset, variant=req.variant, pe=req.pe)))
            preset_config(req.preset, variant=req.variant, pe=req.pe, seed=req.seed, **req.overrides)
        except (ValueError, TypeError, ArithmeticError) as exc:
            raise _error(422, "overrides", str(exc)) from None
        name = req.name or f"{req.variant}-{req.pe}-{secrets.token_hex(3)}"
        params = {"request": {**req.model_dump(), "name": name}, **req.model_dump(), "name": name, "data": str(data),
                  "out": str(catalog.models_dir / name)}
        job_id = submit_named("training", params, "name", f"model {name!r}", lambda: (catalog.models_dir / name).exists()
                              or name in catalog.model_names() or name in active_names("training", "name"))
        return training_view(store.job(job_id))

    # --- models -----------------------------------------------------------------------------------
    @app.get("/v1/models", dependencies=Read, tags=["models"])
    def list_models() -> list[dict]:
        return catalog.models()

    @app.get("/v1/models/{name}", dependencies=Read, tags=["models"])
    def get_model(name: Annotated[str, Path(pattern=NAME_PATTERN)]) -> dict:
        try:
            return catalog.model(name)
        except KeyError as exc:
            raise HTTPException(404, _msg(exc)) from None

    @app.get("/v1/models/{name}/evaluations", dependencies=Read, tags=["models"])
    def model_evaluations(name: Annotated[str, Path(pattern=NAME_PATTERN)]) -> list[dict]:
        """Every evaluation of this model (requested or scheduled), newest first."""
        return [evaluation_view(j) for j in store.jobs("evaluation", limit=10_000) if j["params"]["request"]["model"] == name]

    # --- evaluations ------------------------------------------------------------------------------
    def _evaluation_params(req: EvaluationRequest) -> dict:
        if req.episodes > settings.max_eval_episodes:
            raise _error(422, "episodes", f"at most {settings.max_eval_episodes} episodes (settings: max_eval_episodes)")
        try:
            source, facts = catalog.source(req.model, seed=req.seed, greedy=req.greedy, target_rtg=req.target_rtg)
        except KeyError as exc:
            raise _error(422, "model", _msg(exc)) from None
        import dataclasses

        return {"request": req.model_dump(), "source": dataclasses.asdict(source), "facts": facts, "episodes": req.episodes,
                "seed": req.seed, "workers": settings.eval_workers, "envs": min(8, req.episodes)}

    def evaluation_view(job: dict | None) -> dict:
        view = job_view(job, "evaluation")
        view["model"] = view["request"]["model"]
        return view

    def training_view(job: dict | None) -> dict:
        view = job_view(job, "training")
        view["model"] = view["request"]["name"] if view["state"] == "succeeded" else None
        return view

    StateFilter = Annotated[Optional[Literal[JOB_STATES]], Query(alias="state", description="only jobs in this state")]  # type: ignore[valid-type]

    def job_routes(kind: str, collection: str, view) -> None:
        """GET the list, GET one, DELETE (cancel) one: the same for every kind of job."""

        @app.get(f"/v1/{collection}", dependencies=Read, tags=[collection], name=f"list_{collection}")
        def list_jobs(state_: StateFilter = None) -> list[dict]:
            return [view(j) for j in store.jobs(kind, state=state_)]

        @app.get(f"/v1/{collection}/{{job_id}}", dependencies=Read, tags=[collection], name=f"get_{kind}")
        def get_job(job_id: JobId) -> dict:
            return view(store.job(job_id, kind))

        @app.delete(f"/v1/{collection}/{{job_id}}", dependencies=Write, tags=[collection], name=f"cancel_{kind}")
        def cancel_job(job_id: JobId) -> dict:
            """Cancel: a rollout commits its whole episodes, a training keeps a checkpoint, an evaluation is stopped."""
            view(store.job(job_id, kind))  # 404 if there is none
            return view(jobs.cancel(job_id))

    job_routes("rollout", "rollouts", rollout_view)
    job_routes("training", "trainings", training_view)
    job_routes("evaluation", "evaluations", evaluation_view)

    @app.post("/v1/evaluations", status_code=202, dependencies=Write, tags=["evaluations"])
    def create_evaluation(req: EvaluationRequest) -> dict:
        params = _evaluation_params(req)
        admit()
        return evaluation_view(store.job(jobs.submit("evaluation", params)))


    # --- schedules --------------------------------------------------------------------------------
    def schedule_view(schedule: dict | None) -> dict:
        if schedule is None:
            raise HTTPException(404, "no schedule with that id")
        runs = []
        for fire_row in store.fires(schedule["id"]):
            job = store.job(fire_row["job_id"]) if fire_row["job_id"] else None
            runs.append({"slot": fire_row["slot"], "fired": fire_row["fired"], "model": fire_row["model"], "detail": fire_row["detail"],
                         "job_id": fire_row["job_id"], "state": job["state"] if job else "skipped",
                         "result": job["result"] if job else None})
        return {"id": schedule["id"], **schedule["spec"], "created": schedule["created"], "next_run": scheduler.next_run(schedule["id"]),
                "runs": runs}

    @app.post("/v1/schedules", status_code=201, dependencies=Write, tags=["schedules"])
    def create_schedule(req: ScheduleRequest) -> dict:
        if req.cron is not None:
            try:
                parse_cron(req.cron)
            except ValueError as exc:
                raise _error(422, "cron", str(exc)) from None
        if req.interval_s is not None and req.interval_s < settings.min_schedule_interval_s:
            raise _error(422, "interval_s", f"at least {settings.min_schedule_interval_s} s (settings: min_schedule_interval_s)")
        if req.episodes > settings.max_eval_episodes:
            raise _error(422, "episodes", f"at most {settings.max_eval_episodes} episodes (settings: max_eval_episodes)")
        if req.model is not None:
            try:
                catalog.model(req.model)
            except KeyError as exc:
                raise _error(422, "model", _msg(exc)) from None
        return schedule_view(scheduler.add(req.model_dump()))

    @app.get("/v1/schedules", dependencies=Read, tags=["schedules"])
    def list_schedules() -> list[dict]:
        return [schedule_view(s) for s in store.schedules()]

    @app.get("/v1/schedules/{schedule_id}", dependencies=Read, tags=["schedules"])
    def get_schedule(schedule_id: JobId) -> dict:
        return schedule_view(store.schedule(schedule_id))

    @app.delete("/v1/schedules/{schedule_id}", status_code=204, dependencies=Write, tags=["schedules"])
    def delete_schedule(schedule_id: JobId) -> Response:
        if not scheduler.remove(schedule_id):
            raise HTTPException(404, "no schedule with that id")
        return Response(status_code=204)

    # --- inference --------------------------------------------------------------------------------
    def _target(target_rtg) -> float | None:
        return None if target_rtg == "auto" else float(target_rtg)

    @app.post("/v1/sessions", status_code=201, dependencies=Read, tags=["inference"])
    def open_session(req: SessionRequest) -> dict:
        try:
            session = sessions.open(req.model, target_rtg=_target(req.target_rtg), greedy=req.greedy, seed=req.seed)
        except KeyError as exc:
            raise _error(422, "model", _msg(exc)) from None
        return {"id": session.id, "model": session.model, "target_rtg": session.target_rtg, "ttl_s": settings.session_ttl_s,
                "frame": {"bytes": FRAME_BYTES, "dtype": "uint8", "shape": list(OBS_SHAPE)}}

    @app.get("/v1/sessions/{session_id}", dependencies=Read, tags=["inference"])
    def get_session(session_id: JobId) -> dict:
        row = store.session(session_id)
        if row is None:
            raise HTTPException(404, f"no session {session_id!r}")
        return {**row, "steps": sessions.steps(session_id, default=row["steps"])}

    step_body = {"requestBody": {"required": True, "content": {
        "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        "application/json": {"schema": StepRequest.model_json_schema()}}}}

    @app.post("/v1/sessions/{session_id}/step", dependencies=Read, tags=["inference"], openapi_extra=step_body)
    async def session_step(session_id: JobId, request: Request,
                           reward: Annotated[float, Query(description="reward of the previous action (raw frames only)",
                                                          allow_inf_nan=False, ge=-1e4, le=1e4)] = 0.0) -> dict:
        """One frame in (raw 27,648 bytes as application/octet-stream, or base64 JSON), the action out."""
        body = await request.body()
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype == "application/octet-stream":
            frame = decode_frame(body)
        elif ctype == "application/json":
            try:
                step = StepRequest.model_validate_json(body)
            except ValueError as exc:
                raise HTTPException(422, f"body: expected {{'frame': base64, 'reward': float}} ({_first(exc)})") from None
            frame, reward = decode_frame(_b64(step.frame, "frame")), step.reward
        else:
            raise HTTPException(415, "content-type must be application/octet-stream (raw frame) or application/json (base64 frame)")
        from starlette.concurrency import run_in_threadpool

        return await run_in_threadpool(sessions.step, session_id, frame, reward)

    @app.delete("/v1/sessions/{session_id}", dependencies=Read, tags=["inference"])
    def close_session(session_id: JobId) -> dict:
        return sessions.close(session_id)

    @app.post("/v1/act", dependencies=Read, tags=["inference"])
    def act(req: ActRequest) -> dict:
        """Stateless, for debugging: a Decision Transformer's action from a whole context."""
        import torch

        try:
            model, weights = sessions.load(req.model)
        except KeyError as exc:
            raise _error(422, "model", _msg(exc)) from None
        if model["kind"] != "decision-transformer":
            raise _error(422, "model", f"/v1/act takes a Decision Transformer; {req.model!r} is {model['kind']} (use a session)")
        dt, _ = weights
        K = dt.cfg.context_len
        n = len(req.frames)
        if n > K:
            raise _error(422, "frames", f"at most {K} frames (the model's context)")
        if len(req.actions) != n - 1 or len(req.rewards) != n - 1:
            raise _error(422, "actions", f"give {n - 1} actions and {n - 1} rewards for {n} frames (one per frame but the last)")
        for i, a in enumerate(req.actions):
            if len(a) != len(ACTION_NVEC) or any(not 0 <= v < k for v, k in zip(a, ACTION_NVEC)):
                raise _error(422, "actions", f"actions[{i}] = {a}: expected 4 sub-actions in ranges {ACTION_NVEC}")
        if not all(np.isfinite(req.rewards)):
            raise _error(422, "rewards", "rewards must be finite")
        frames = np.stack([decode_frame(_b64(f, f"frames[{i}]")) for i, f in enumerate(req.frames)])
        target = _target(req.target_rtg)
        if target is None:
            target = float(model["card"]["data"]["return"]["max"])
        rtg = target - np.concatenate([[0.0], np.cumsum(req.rewards)])
        actions = np.array(req.actions + [[0, 0, 0, 0]], np.int64)
        with torch.inference_mode():
            logits = dt(torch.tensor(rtg, dtype=torch.float32)[None, :, None], torch.from_numpy(frames)[None],
                        torch.from_numpy(actions)[None], torch.tensor([[req.timestep]]), inference=True)[0, -1]
        parts = torch.split(logits, ACTION_NVEC)
        if req.greedy:
            chosen = [int(p.argmax()) for p in parts]
        else:
            chosen = [int(torch.multinomial(torch.softmax(p, -1), 1)) for p in parts]
        return {"model": req.model, "target_rtg": target, **action_json(chosen),
                "probabilities": [torch.softmax(p, -1).tolist() for p in parts]}

    return app


def _b64(text: str, field: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise HTTPException(422, f"{field}: not valid base64") from None


def _first(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__


def _check_override_types(overrides: dict, defaults: dict) -> None:
    """An override must have its field's type (an int may stand for a float)."""
    flat = {**{k: v for k, v in defaults.items() if k != "model"}, **defaults.get("model", {})}
    for key, value in overrides.items():
        if key in ("variant", "pe", "seed"):
            raise ValueError(f"{key!r} is a request field, not an override")
        default = flat.get(key)
        if default is None:
            continue
        ok = (isinstance(value, bool) == isinstance(default, bool)) and (
            isinstance(value, type(default)) or (isinstance(default, float) and isinstance(value, int)))
        if isinstance(default, (list, tuple)):
            ok = False
        if not ok:
            raise ValueError(f"override {key}={value!r}: expected a {type(default).__name__} (default {default!r})")
