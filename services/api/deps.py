"""What the routers share: the services on ``app.state`` as ``Annotated`` dependencies, the bearer-token
scopes (``Read``; ``Caller`` and ``WriteCaller``, which also name the calling token: the owner of a
session, a job or a schedule), the ``JobId`` path type, the documented error responses (``errors``)
and the ways a route words an error (``named_in``, ``reading``, ``unparsable_because``), the job
queue's admission and name reservation, and the list/get/cancel routes every kind of job has."""

import contextlib
import hashlib
import secrets
import sys
import threading
from typing import Annotated, Callable, Literal, Optional

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.api.schemas import ErrorResponse
from services.catalog import Catalog
from services.errors import Conflict, Forbidden, Invalid, NotFound, ServiceError, Unreadable, message
from services.jobs import JobManager
from services.limits import admit_job
from services.schedules import Scheduler
from services.sessions import Sessions
from services.settings import Settings
from services.store import ACTIVE, JOB_STATES, Store


# --- the services, built by create_app and kept on app.state -------------------------------------
async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> Store:
    return request.app.state.store


async def get_catalog(request: Request) -> Catalog:
    return request.app.state.catalog


async def get_jobs(request: Request) -> JobManager:
    return request.app.state.jobs


async def get_scheduler(request: Request) -> Scheduler:
    return request.app.state.scheduler


async def get_sessions(request: Request) -> Sessions:
    return request.app.state.sessions


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
CatalogDep = Annotated[Catalog, Depends(get_catalog)]
JobsDep = Annotated[JobManager, Depends(get_jobs)]
SchedulerDep = Annotated[Scheduler, Depends(get_scheduler)]
SessionsDep = Annotated[Sessions, Depends(get_sessions)]


# --- auth ----------------------------------------------------------------------------------------
bearer = HTTPBearer(auto_error=False, description="a token from settings (CORRIDOR_TOKENS)")


def scope_of(tokens: dict[str, str], credentials: Optional[HTTPAuthorizationCredentials]) -> str:
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise HTTPException(401, "missing bearer token: send 'Authorization: Bearer <token>'", headers={"WWW-Authenticate": "Bearer"})
    for token, scope in tokens.items():
        if secrets.compare_digest(token.encode(), credentials.credentials.encode()):
            return scope
    raise HTTPException(401, "unknown bearer token", headers={"WWW-Authenticate": "Bearer"})


async def read_scope(settings: SettingsDep, credentials: Annotated[Optional[HTTPAuthorizationCredentials], Depends(bearer)]) -> str:
    return scope_of(settings.tokens, credentials)


async def write_scope(settings: SettingsDep, credentials: Annotated[Optional[HTTPAuthorizationCredentials], Depends(bearer)]) -> str:
    scope = scope_of(settings.tokens, credentials)
    if scope != "write":
        raise HTTPException(403, f"this token has scope '{scope}'; this route needs scope 'write'")
    return scope


def token_id(token: str) -> str:
    """A stable id of a bearer token (16 hex digits of its SHA-256): what owns a session; the token
    itself is never stored."""
    return hashlib.sha256(token.encode()).hexdigest()[:16]


async def calling_token(settings: SettingsDep, credentials: Annotated[Optional[HTTPAuthorizationCredentials], Depends(bearer)]) -> str:
    """The id of the caller's token (read scope at least). The token checks are ``async`` only so that
    FastAPI runs them on the event loop: as plain functions each cost a hop to the thread pool (measured:
    two of the three hops of a session step)."""
    scope_of(settings.tokens, credentials)
    return token_id(credentials.credentials)


async def writing_token(settings: SettingsDep, credentials: Annotated[Optional[HTTPAuthorizationCredentials], Depends(bearer)]) -> str:
    """The id of the caller's token, which must have write scope: the owner of the jobs and schedules it submits."""
    await write_scope(settings, credentials)
    return token_id(credentials.credentials)


def owns(owner: str | None, caller: str) -> bool:
    """Whether ``caller`` may cancel, continue or delete what ``owner`` submitted: only that token may (a
    job or schedule submitted before jobs had owners, or by the server itself, is anyone's with write scope)."""
    return owner is None or owner == caller


def check_owner(thing: str, owner: str | None, caller: str, action: str) -> None:
    """Only the token that submitted a job or a schedule may ``action`` it (403 for another token, ``owns``)."""
    if not owns(owner, caller):
        raise Forbidden(f"{thing} was submitted with another token; only that token may {action} it")


def credentials_of(authorization: str) -> Optional[HTTPAuthorizationCredentials]:
    """An ``Authorization`` header's scheme and credentials, as ``HTTPBearer`` reads them (None without both)."""
    scheme, _, token = authorization.partition(" ")
    return HTTPAuthorizationCredentials(scheme=scheme, credentials=token.strip()) if scheme and token.strip() else None


def stream_caller(settings: Settings, headers) -> str:
    """The id of the token on a WebSocket handshake's ``Authorization: Bearer`` header (read scope at
    least; the same 401s as a route's)."""
    credentials = credentials_of(headers.get("authorization", ""))
    scope_of(settings.tokens, credentials)
    return token_id(credentials.credentials)


Read = [Depends(read_scope)]
Caller = Annotated[str, Depends(calling_token)]  # checks the read scope itself: a route taking it needs no Read
WriteCaller = Annotated[str, Depends(writing_token)]  # checks the write scope itself (403 for a read token)
JobId = Annotated[str, Path(pattern=r"^[0-9a-f]{16}$", description="a job id")]


# --- errors --------------------------------------------------------------------------------------
ERROR_STATUSES = {
    401: "missing or unknown bearer token",
    403: "the token's scope is 'read' and the route needs 'write', or the job or schedule is another token's",
    404: "no such resource",
    409: ("the name is taken, a stored file of it (a model card, a dataset) cannot be read, or the job is not in a state "
          "for this (a cancel of a finished job, a continue of a running one)"),
    410: "the session is closed or expired",
    413: "request body larger than settings: max_body_bytes",
    415: "the body's content-type is not one the route takes: application/json (a step also application/octet-stream)",
    422: "the request is not valid: `detail` lists each field and what is wrong",
    429: "the job queue or the session limit is full; try again later",
}


def error_detail(exc: ServiceError):
    """A domain error's ``detail``: the message, or the list naming where when the error names a
    request field (and always for 422: a 422's detail is a list). The REST handler and the session
    stream both word errors with it."""
    detail = message(exc)
    if exc.field is not None or exc.status == 422:
        detail = [{"loc": ["body"] + ([exc.field] if exc.field else []), "msg": detail, "type": "value_error"}]
    return detail


def unparsable_because(cause: BaseException | None) -> str:
    """Why Python's JSON parser gave up on a body that is not a JSON syntax error (FastAPI chains the
    parser's error to its 400)."""
    if isinstance(cause, UnicodeDecodeError):
        return "the body is not valid JSON (not UTF-8 text)"
    if isinstance(cause, RecursionError):
        return "the body is nested too deeply to parse (arrays or objects inside one another)"
    if isinstance(cause, ValueError) and "integer string conversion" in str(cause):
        digits = sys.get_int_max_str_digits()
        return f"the body holds an integer with more than {digits} digits (JSON numbers here are at most {digits} digits)"
    return f"the body could not be parsed as JSON ({type(cause).__name__ if cause else 'unknown error'})"


def errors(*statuses: int) -> dict[int | str, dict]:
    """The ``responses=`` of a route: each of its error statuses, all with the one ``ErrorResponse`` body."""
    return {status: {"model": ErrorResponse, "description": ERROR_STATUSES[status]} for status in statuses}


@contextlib.contextmanager
def named_in(field: str):
    """A name the request body gives (``field``): one that is not there makes the request invalid,
    422 naming the field (a name in the path that is not there stays 404)."""
    try:
        yield
    except NotFound as exc:
        raise Invalid(message(exc), field=field) from None


@contextlib.contextmanager
def reading(what: str, name: str):
    """Reading ``what`` ``name`` itself (GET of it): a file of it that cannot be read is a 409 that
    says which one it is."""
    try:
        yield
    except Unreadable as exc:
        raise Unreadable(f"{what} {name!r} cannot be read: {exc}") from None


# --- the job queue -------------------------------------------------------------------------------
# a name check, the queue's admission and the submit that reserves both happen together
# (reentrant: submit_named admits through submit_admitted)
_submitting = threading.RLock()


def active_names(store: Store, kind: str, key: str) -> set[str]:
    return {j["params"]["request"][key] for state in ACTIVE for j in store.jobs(kind, state=state, limit=10_000)}


def dataset_not_written_by(store: Store, job: dict) -> str | None:
    """Why the dataset named in rollout ``job`` is not the one that job (or a rollout it continues)
    wrote, or None if it is. A rollout cancelled or interrupted before it started frees its dataset's
    name, so another rollout may have written a dataset of that name since: the writer of what is on
    disk is the newest rollout of that name that started."""
    name = job["params"]["request"]["dataset"]
    chain, link = [], job
    while link is not None and link["id"] not in chain:
        chain.append(link["id"])
        link = store.job(link["params"]["continues"], "rollout") if link["params"].get("continues") else None
    writer = store.newest_started("rollout", "dataset", name)
    own = "it never started" if not job["started"] else "it wrote an earlier dataset of that name"
    if writer is None:
        return f"no rollout of this server wrote dataset {name!r} ({own})"
    if writer["id"] not in chain:
        return f"dataset {name!r} is rollout {writer['id']}'s ({own})"
    return None


def submit_admitted(jobs: JobManager, store: Store, settings: Settings, kind: str, params: dict, **submit) -> str:
    """Admit (``limits.admit_job``: Busy when the queue is full) and submit under one lock, so two
    requests, or a request and a schedule firing, cannot both take the queue's last place."""
    with _submitting:
        admit_job(settings, store.count_active())
        return jobs.submit(kind, params, **submit)


def submit_named(jobs: JobManager, store: Store, settings: Settings, kind: str, params: dict, field: str | None, what: str,
                 taken: Callable[[], bool], owner: str | None = None, refusal: str | None = None) -> str:
    """Check a name, admit and submit under one lock, so two requests cannot take the same name
    (409: ``refusal``, or '``what`` already exists; choose another name', naming ``field``)."""
    with _submitting:
        if taken():
            raise Conflict(refusal or f"{what} already exists; choose another name", field=field)
        return submit_admitted(jobs, store, settings, kind, params, owner=owner)


def job_view(job: dict | None, kind: str) -> dict:
    if job is None:
        raise NotFound(f"no {kind} job with that id")
    return {"id": job["id"], "kind": job["kind"], "state": job["state"], "request": job["params"]["request"],
            "progress": job["progress"], "result": job["result"], "error": job["error"], "schedule_id": job["schedule_id"],
            "created": job["created"], "started": job["started"], "finished": job["finished"]}


LIST_DEFAULT, LIST_MAX = 100, 1000  # jobs a list answers, newest first: by default, and at most
ListLimit = Annotated[int, Query(ge=1, le=LIST_MAX, description=f"the newest this many (default {LIST_DEFAULT})")]
StateFilter = Annotated[Optional[Literal[JOB_STATES]], Query(alias="state", description="only jobs in this state")]  # type: ignore[valid-type]


def job_routes(router: APIRouter, kind: str, collection: str, view: Callable[[dict | None], dict]) -> None:
    """GET the list, GET one, DELETE (cancel) one: the same for every kind of job.

    The routes take their tag from ``router`` (one router per collection).
    """

    @router.get(f"/v1/{collection}", dependencies=Read, name=f"list_{collection}", responses=errors(401, 422))
    def list_jobs(store: StoreDep, state_: StateFilter = None, limit: ListLimit = LIST_DEFAULT) -> list[dict]:
        """The newest ``limit`` jobs, newest first."""
        return [view(j) for j in store.jobs(kind, state=state_, limit=limit)]

    @router.get(f"/v1/{collection}/{{job_id}}", dependencies=Read, name=f"get_{kind}", responses=errors(401, 404, 422))
    def get_job(job_id: JobId, store: StoreDep) -> dict:
        return view(store.job(job_id, kind))

    @router.delete(f"/v1/{collection}/{{job_id}}", name=f"cancel_{kind}", responses=errors(401, 403, 404, 409, 422))
    def cancel_job(job_id: JobId, store: StoreDep, jobs: JobsDep, caller: WriteCaller) -> dict:
        """Cancel a queued or running job: a rollout commits its whole episodes (its dataset stays,
        and may be continued), a training stops and its run goes (never registered: the name is free
        again), an evaluation is stopped. Only the token that submitted the job may (403); a job that
        has ended already is a 409 saying how."""
        job = store.job(job_id, kind)
        state = view(job)["state"]  # 404 if there is none
        check_owner(f"{kind} job {job_id}", job["owner"], caller, "cancel")
        if state not in ACTIVE:
            raise Conflict(f"{kind} job {job_id} has ended ({state}); only a queued or running job is cancelled")
        return view(jobs.cancel(job_id))
