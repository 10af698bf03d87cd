"""Training routes: submit a Decision Transformer training job on a dataset (its model joins the
catalog when it succeeds), and list, get and cancel trainings."""

import secrets

from fastapi import APIRouter

from services.api.deps import (CatalogDep, JobsDep, SettingsDep, StoreDep, Write, active_names, error, job_routes, job_view,
                               submit_named)
from services.api.schemas import TrainingRequest
from services.errors import message

router = APIRouter(tags=["trainings"])


def training_view(job: dict | None) -> dict:
    view = job_view(job, "training")
    view["model"] = view["request"]["name"] if view["state"] == "succeeded" else None
    return view


@router.post("/v1/trainings", status_code=202, dependencies=Write)
def create_training(req: TrainingRequest, settings: SettingsDep, catalog: CatalogDep, store: StoreDep, jobs: JobsDep) -> dict:
    # lazy: keeps start-up fast
    from training.config import preset_config
    from training.train import config_to_json

    try:
        data = catalog.dataset_path(req.dataset)
    except KeyError as exc:
        raise error(422, "dataset", message(exc)) from None
    try:
        _check_override_types(req.overrides, config_to_json(preset_config(req.preset, variant=req.variant, pe=req.pe)))
        preset_config(req.preset, variant=req.variant, pe=req.pe, seed=req.seed, **req.overrides)
    except (ValueError, TypeError, ArithmeticError) as exc:
        raise error(422, "overrides", str(exc)) from None
    name = req.name or f"{req.variant}-{req.pe}-{secrets.token_hex(3)}"
    params = {"request": {**req.model_dump(), "name": name}, **req.model_dump(), "name": name, "data": str(data),
              "out": str(catalog.models_dir / name)}
    job_id = submit_named(jobs, store, settings, "training", params, "name", f"model {name!r}",
                          lambda: (catalog.models_dir / name).exists() or name in catalog.model_names()
                          or name in active_names(store, "training", "name"))
    return training_view(store.job(job_id))


job_routes(router, "training", "trainings", training_view)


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
