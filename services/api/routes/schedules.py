"""Schedule routes: create, list, get and delete evaluation schedules (cron or interval, of one model or
of the newest model of a variant), each shown with its runs."""

from fastapi import APIRouter, Response

from services.api.deps import CatalogDep, JobId, Read, SchedulerDep, SettingsDep, StoreDep, WriteCaller, check_owner, errors, named_in
from services.api.schemas import ScheduleRequest
from services.errors import Invalid, NotFound
from services.limits import check_episodes, check_schedules
from services.schedules import Scheduler
from services.store import Store

router = APIRouter(tags=["schedules"])


def schedule_view(store: Store, scheduler: Scheduler, schedule: dict | None) -> dict:
    if schedule is None:
        raise NotFound("no schedule with that id")
    runs = []
    for fire_row in store.fires(schedule["id"]):
        job = store.job(fire_row["job_id"]) if fire_row["job_id"] else None
        runs.append({"slot": fire_row["slot"], "fired": fire_row["fired"], "model": fire_row["model"], "detail": fire_row["detail"],
                     "job_id": fire_row["job_id"], "state": job["state"] if job else "skipped",
                     "result": job["result"] if job else None})
    return {"id": schedule["id"], **schedule["spec"], "created": schedule["created"], "next_run": scheduler.next_run(schedule["id"]),
            "runs": runs, "runs_total": store.fire_count(schedule["id"])}  # runs: the newest 100 firings


@router.post("/v1/schedules", status_code=201, responses=errors(401, 403, 409, 413, 415, 422))
def create_schedule(req: ScheduleRequest, settings: SettingsDep, catalog: CatalogDep, store: StoreDep,
                    scheduler: SchedulerDep, owner: WriteCaller) -> dict:
    if req.interval_s is not None and req.interval_s < settings.min_schedule_interval_s:
        raise Invalid(f"interval_s {req.interval_s:g} s is less than the minimum of {settings.min_schedule_interval_s:g} s "
                      "(settings: min_schedule_interval_s)", field="interval_s")
    check_episodes(settings, req.episodes)
    check_schedules(settings, len(store.schedules()))  # early, before the model is loaded; again as it is stored
    if req.model is not None:
        with named_in("model"):  # its firings' evaluations, checked now (a model that takes no target_rtg, say)
            catalog.source(req.model, target_rtg=req.target_rtg)
    return schedule_view(store, scheduler, scheduler.add(req.model_dump(), owner, admit=lambda n: check_schedules(settings, n)))


@router.get("/v1/schedules", dependencies=Read, responses=errors(401))
def list_schedules(store: StoreDep, scheduler: SchedulerDep) -> list[dict]:
    return [schedule_view(store, scheduler, s) for s in store.schedules()]


@router.get("/v1/schedules/{schedule_id}", dependencies=Read, responses=errors(401, 404, 422))
def get_schedule(schedule_id: JobId, store: StoreDep, scheduler: SchedulerDep) -> dict:
    return schedule_view(store, scheduler, store.schedule(schedule_id))


@router.delete("/v1/schedules/{schedule_id}", status_code=204, responses=errors(401, 403, 404, 422))
def delete_schedule(schedule_id: JobId, store: StoreDep, scheduler: SchedulerDep, caller: WriteCaller) -> Response:
    """Delete a schedule: only the token that made it may (403); its past firings' jobs stay."""
    schedule = store.schedule(schedule_id)
    if schedule is not None:
        check_owner(f"schedule {schedule_id}", schedule["owner"], caller, "delete")
    if not scheduler.remove(schedule_id):
        raise NotFound("no schedule with that id")
    return Response(status_code=204)
