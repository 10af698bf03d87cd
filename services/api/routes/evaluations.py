"""Evaluation routes: submit an evaluation job (episodes of a model in the environment), and list, get
and cancel evaluations; ``evaluation_params`` also builds the jobs the scheduler fires."""

import dataclasses
import secrets

from fastapi import APIRouter

from services.api.deps import CatalogDep, JobsDep, SettingsDep, StoreDep, WriteCaller, errors, job_routes, job_view, named_in, submit_admitted
from services.api.schemas import EvaluationRequest
from services.catalog import Catalog
from services.limits import EVAL_ENVS_PER_WORKER, check_episodes
from services.settings import Settings

router = APIRouter(tags=["evaluations"])


def evaluation_params(settings: Settings, catalog: Catalog, req: EvaluationRequest) -> dict:
    check_episodes(settings, req.episodes)
    with named_in("model"):
        source, facts = catalog.source(req.model, seed=req.seed, greedy=req.greedy, target_rtg=req.target_rtg)
    return {"request": req.model_dump(), "source": dataclasses.asdict(source), "facts": facts, "episodes": req.episodes,
            "seed": req.seed, "workers": settings.eval_workers,
            "envs": min(EVAL_ENVS_PER_WORKER, req.episodes, settings.max_envs_per_request // settings.eval_workers), "record": req.record,
            "recordings_dir": str(settings.home / "recordings" / secrets.token_hex(8))}


def evaluation_view(job: dict | None) -> dict:
    view = job_view(job, "evaluation")
    view["model"] = view["request"]["model"]
    return view


job_routes(router, "evaluation", "evaluations", evaluation_view)


@router.post("/v1/evaluations", status_code=202, responses=errors(401, 403, 409, 413, 415, 422, 429))
def create_evaluation(req: EvaluationRequest, settings: SettingsDep, catalog: CatalogDep, store: StoreDep, jobs: JobsDep,
                      owner: WriteCaller) -> dict:
    params = evaluation_params(settings, catalog, req)
    return evaluation_view(store.job(submit_admitted(jobs, store, settings, "evaluation", params, owner=owner)))
