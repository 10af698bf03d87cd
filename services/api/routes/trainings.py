"""Training routes: submit a Decision Transformer training job on a dataset (its model joins the
catalog when it succeeds), and list, get and cancel trainings. The job holds the request's
TrainConfig as JSON and trains exactly that."""

import dataclasses
import secrets

from fastapi import APIRouter

from services.api.deps import (CatalogDep, JobsDep, SettingsDep, StoreDep, WriteCaller, active_names, errors, job_routes, job_view,
                               named_in, submit_named)
from services.api.schemas import TrainingRequest

router = APIRouter(tags=["trainings"])


def training_view(job: dict | None) -> dict:
    view = job_view(job, "training")
    view["model"] = view["request"]["name"] if view["state"] == "succeeded" else None
    return view


@router.post("/v1/trainings", status_code=202, responses=errors(401, 403, 409, 413, 415, 422, 429))
def create_training(req: TrainingRequest, settings: SettingsDep, catalog: CatalogDep, store: StoreDep, jobs: JobsDep,
                    owner: WriteCaller) -> dict:
    with named_in("dataset"):
        data = catalog.dataset_path(req.dataset)
    name = req.name or f"{req.variant}-{req.pe}-{secrets.token_hex(3)}"
    params = {"request": {**req.model_dump(), "name": name}, "config": dataclasses.asdict(req.config), "name": name,
              "data": str(data), "out": str(catalog.models_dir / name)}
    job_id = submit_named(jobs, store, settings, "training", params, "name", f"model {name!r}",
                          lambda: (catalog.models_dir / name).exists() or name in catalog.model_names()
                          or name in active_names(store, "training", "name"), owner=owner)
    return training_view(store.job(job_id))


job_routes(router, "training", "trainings", training_view)

