"""Rollout routes: submit a rollout job (it writes a new dataset), continue an interrupted or cancelled
one into its dataset, and list, get and cancel rollouts."""

from fastapi import APIRouter
from pydantic import ValidationError

from datasets.manifest import MANIFEST_NAME
from services.api.deps import (CatalogDep, JobId, JobsDep, SettingsDep, StoreDep, WriteCaller, active_names, check_owner,
                               dataset_not_written_by, errors, job_routes, job_view, submit_named)
from services.api.schemas import RolloutRequest
from services.errors import Conflict, Invalid
from services.limits import check_rollout
from services.policy_factory import RANDOM
from workers.rollout_config import RolloutConfig

router = APIRouter(tags=["rollouts"])


def rollout_view(job: dict | None) -> dict:
    view = job_view(job, "rollout")
    done = view["result"] or view["progress"] or {}
    # steps: committed (in the dataset's manifest); steps_written: written by the workers, committed or not
    view.update(steps=done.get("steps", 0), steps_written=max(done.get("steps_written", 0), done.get("steps", 0)),
                target_steps=view["request"]["steps"], episodes=done.get("episodes", 0), mean_return=done.get("mean_return"),
                dataset=view["request"]["dataset"])
    return view


def check_policy(catalog, policy: str) -> None:
    if policy != RANDOM and policy not in catalog.registry.names():
        raise Invalid(f"unknown policy {policy!r}; choose one of {', '.join(catalog.registry.names() + [RANDOM])}", field="policy")


def check_config(req: RolloutRequest, out) -> None:
    """The job's config built now, as the job builds it (``services.jobs.rollout_job``): the rules
    across fields (policy 'random' takes no mixing knobs, shards per worker) refuse the request with its words."""
    try:
        RolloutConfig.from_knobs(out=out, **req.model_dump(exclude={"dataset"}))
    except ValueError as exc:
        raise Invalid(str(exc)) from None


def continuable(store, catalog, job: dict) -> bool:
    """Whether ``job`` is a rollout that may be continued into its dataset: interrupted or cancelled,
    not continued yet, and its dataset there and its own (what the continue route checks of it, but
    the request's standing against this server's settings and the caller's token)."""
    if job["state"] not in ("interrupted", "cancelled") or (job["progress"] or {}).get("continued_by"):
        return False
    name = job["params"]["request"]["dataset"]
    return (catalog.dataset_path(name, exists=False) / MANIFEST_NAME).is_file() and dataset_not_written_by(store, job) is None


@router.post("/v1/rollouts", status_code=202, responses=errors(401, 403, 409, 413, 415, 422, 429))
def create_rollout(req: RolloutRequest, settings: SettingsDep, catalog: CatalogDep, store: StoreDep, jobs: JobsDep,
                   owner: WriteCaller) -> dict:
    check_rollout(settings, req.steps, req.workers, req.envs_per_worker)
    check_policy(catalog, req.policy)
    out = catalog.dataset_path(req.dataset, exists=False)
    check_config(req, out)
    params = {"request": req.model_dump(), **req.model_dump(), "out": str(out), "ray_address": settings.ray_address,
              "registry": str(catalog.registry.root)}
    job_id = submit_named(jobs, store, settings, "rollout", params, "dataset", f"dataset {req.dataset!r}",
                          lambda: out.exists() or req.dataset in active_names(store, "rollout", "dataset"), owner=owner)
    return rollout_view(store.job(job_id))


@router.post("/v1/rollouts/{job_id}/continue", status_code=202, responses=errors(401, 403, 404, 409, 413, 422, 429))
def continue_rollout(job_id: JobId, settings: SettingsDep, catalog: CatalogDep, store: StoreDep, jobs: JobsDep,
                     owner: WriteCaller) -> dict:
    """Continue an interrupted (or cancelled) rollout into its dataset: every shard it committed is
    kept, and a new job adds whole episodes, from new seed streams into new shard files, until the
    request's ``steps`` are committed in all. Its progress counts the dataset's steps."""
    job = store.job(job_id, "rollout")
    old = rollout_view(job)  # 404 if there is none
    check_owner(f"rollout {job_id}", job["owner"], owner, "continue")
    if old["state"] not in ("interrupted", "cancelled"):
        raise Conflict(f"rollout {job_id} is {old['state']}; only an interrupted or cancelled rollout is continued")
    if (job["progress"] or {}).get("continued_by"):
        raise Conflict(f"rollout {job_id} was continued already, by job {job['progress']['continued_by']}")
    # the request passed when the rollout started: what may have changed is the server (its checks, limits, policies)
    stale = f"rollout {job_id}'s request no longer passes this server's checks: "
    try:
        req = RolloutRequest.model_validate(old["request"])
    except ValidationError as exc:
        raise Conflict(stale + "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())) from None
    try:
        check_rollout(settings, req.steps, req.workers, req.envs_per_worker)
        check_policy(catalog, req.policy)
        check_config(req, catalog.dataset_path(req.dataset, exists=False))
    except Invalid as exc:
        raise Conflict(stale + str(exc)) from None
    catalog.dataset_path(req.dataset)  # 404 if it never got a manifest
    if (not_its := dataset_not_written_by(store, job)) is not None:
        raise Conflict(f"rollout {job_id} has nothing to continue: {not_its}")
    params = {**job["params"], "continues": job_id}
    new_id = submit_named(jobs, store, settings, "rollout", params, None, f"a rollout into dataset {req.dataset!r}",
                          lambda: req.dataset in active_names(store, "rollout", "dataset"), owner=owner,
                          refusal=f"dataset {req.dataset!r} has a queued or running rollout; wait for it to end, or cancel it")
    store.update_job(job_id, progress={**(job["progress"] or {}), "continued_by": new_id})
    return rollout_view(store.job(new_id))


job_routes(router, "rollout", "rollouts", rollout_view)
