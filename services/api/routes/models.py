"""Model routes: list the trained models and exported policies in the catalog, one model's card, and its evaluations."""

from typing import Annotated

from fastapi import APIRouter, Path

from datasets.names import NAME_PATTERN
from services.api.deps import CatalogDep, Read, StoreDep, errors, reading
from services.api.routes.evaluations import evaluation_view

router = APIRouter(tags=["models"])


@router.get("/v1/models", dependencies=Read, responses=errors(401))
def list_models(catalog: CatalogDep) -> list[dict]:
    return catalog.models()


@router.get("/v1/models/{name}", dependencies=Read, responses=errors(401, 404, 409, 422))
def get_model(name: Annotated[str, Path(pattern=NAME_PATTERN)], catalog: CatalogDep) -> dict:
    with reading("model", name):
        return catalog.model(name)


@router.get("/v1/models/{name}/evaluations", dependencies=Read, responses=errors(401, 404, 409, 422))
def model_evaluations(name: Annotated[str, Path(pattern=NAME_PATTERN)], store: StoreDep, catalog: CatalogDep) -> list[dict]:
    """Every evaluation of this model (requested or scheduled), newest first; 404 for a name that is
    neither a model nor the model of any evaluation."""
    evaluations = [evaluation_view(j) for j in store.jobs("evaluation", limit=10_000) if j["params"]["request"]["model"] == name]
    if not evaluations:
        with reading("model", name):
            catalog.model(name)  # NotFound naming the models
    return evaluations
