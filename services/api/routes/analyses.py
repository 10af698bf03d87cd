"""Attention-analysis routes: submit an analysis job (``corridor attention`` on a trained Decision
Transformer, in its own Ray actor), list, get and cancel analyses, and fetch the figures and
numbers they wrote (under ``<CORRIDOR_HOME>/analyses/<id>/``)."""

import secrets
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import APIRouter, Path
from fastapi.responses import FileResponse

from services.api.deps import (CatalogDep, JobId, JobsDep, Read, SettingsDep, StoreDep, WriteCaller, errors, job_routes, job_view,
                               named_in, submit_admitted)
from services.api.schemas import AnalysisRequest
from services.errors import Invalid, NotFound
from services.policy_factory import DT

router = APIRouter(tags=["analyses"])
MEDIA = {".png": "image/png", ".json": "application/json"}


def analysis_view(job: dict | None) -> dict:
    view = job_view(job, "analysis")
    view["model"] = view["request"]["model"]
    return view


job_routes(router, "analysis", "analyses", analysis_view)


@router.post("/v1/analyses", status_code=202, responses=errors(401, 403, 409, 413, 415, 422, 429))
def create_analysis(req: AnalysisRequest, settings: SettingsDep, catalog: CatalogDep, store: StoreDep, jobs: JobsDep,
                    owner: WriteCaller) -> dict:
    """Play ``episodes`` seeded episodes with a Decision Transformer and record its attention."""
    with named_in("model"):
        source, facts = catalog.source(req.model, seed=req.seed, greedy=True, target_rtg=req.target_rtg)
    if source.kind != DT:
        raise Invalid(f"{req.model!r} is {facts['kind']}: it has no attention to analyse; choose a Decision Transformer", field="model")
    context = catalog.decision_transformer(req.model)[0].cfg.context_len
    if req.heatmap_steps > context:
        raise Invalid(f"heatmap_steps {req.heatmap_steps} is longer than {req.model!r}'s context of {context} steps",
                      field="heatmap_steps")
    heatmap_steps = req.heatmap_steps
    out = settings.home / "analyses" / secrets.token_hex(8)
    params = {"request": req.model_dump(), "run_dir": source.name, "model": req.model, "out": str(out), "target_rtg": facts["target_rtg"],
              "episodes": req.episodes, "seed": req.seed, "heatmap_steps": heatmap_steps}
    return analysis_view(store.job(submit_admitted(jobs, store, settings, "analysis", params, owner=owner)))


@router.get("/v1/analyses/{job_id}/files/{path:path}", dependencies=Read, responses=errors(401, 404, 422))
def analysis_file(job_id: JobId, path: Annotated[str, Path(max_length=200)], store: StoreDep) -> FileResponse:
    """A figure (PNG) or the numbers (JSON) an analysis wrote; ``path`` as listed in its result's ``files``."""
    job = store.job(job_id, "analysis")
    if job is None:
        raise NotFound("no analysis job with that id")
    files = (job["result"] or {}).get("files", [])
    if path not in files:  # only names the job listed: never a path built from the request
        raise NotFound(f"analysis {job_id} has no file {path!r}" + ("" if files else " (it has not finished)"))
    target = FilePath(job["params"]["out"]) / files[files.index(path)]
    if not target.is_file():
        raise NotFound(f"analysis {job_id}'s file {path!r} is no longer on the server's disk")
    return FileResponse(target, media_type=MEDIA.get(target.suffix, "application/octet-stream"))
