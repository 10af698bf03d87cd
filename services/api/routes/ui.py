"""The dashboard at ``/ui``: one static page and the HTML fragments it loads.

Server-rendered (Jinja2) fragments and server-side SVG charts, fetched by ~190 lines of plain
JavaScript (``static/app.js``) that send the bearer token as a header: no CDN, no build step, no
charting library; a page is a few KB. The page asks for a token once and keeps it in
``sessionStorage``; it never goes in a URL (media are fetched with the header, as blobs). The
fragments need the read scope; controls that change anything (cancel, submit, delete) are
rendered only for a write token, those of one job or schedule (cancel, continue, delete) only for
the token that submitted it, and the API checks both again when they are used. Where the
server knows the options (models, policies, datasets, variants, PE modes, presets) a form offers
them as choices.
"""

import datetime
import functools
import time
from pathlib import Path as FilePath
from typing import Annotated, NamedTuple

from fastapi import APIRouter, Depends, Path
from fastapi.responses import FileResponse, HTMLResponse
from jinja2 import Environment, FileSystemLoader, select_autoescape

from datasets.names import NAME_PATTERN
from services.api import charts
from services.api.deps import CatalogDep, JobId, SchedulerDep, SettingsDep, StoreDep, calling_token, owns, read_scope, reading
from services.api.routes.rollouts import continuable
from services.api.schemas import AnalysisRequest, EvaluationRequest, RolloutRequest, ScheduleRequest
from services.errors import NotFound
from services.policy_factory import DT, RANDOM
from services.store import ACTIVE  # a page showing a job in one of these states refreshes itself (app.js: data-poll)
from training.action_structure import cached_analysis
from workers.policy_knobs import INFERENCE_MODES
from workers.replay import MEDIA_TYPES

HERE = FilePath(__file__).resolve().parents[1]
TEMPLATES = Environment(loader=FileSystemLoader(HERE / "templates"), autoescape=select_autoescape(["html"]))
TEMPLATES.globals["ACTIVE"] = ACTIVE  # a job in these states is cancelled, and its page refreshes itself
Scope = Annotated[str, Depends(read_scope)]


class Viewer(NamedTuple):
    """Who is looking: the token's scope and id, so a page offers only the controls the API would take."""

    scope: str
    token: str

    @property
    def can_write(self) -> bool:
        return self.scope == "write"

    def may_change(self, owner: str | None) -> bool:
        """Cancel, continue or delete a job or schedule: its submitter's token only, as the API checks it."""
        return self.can_write and owns(owner, self.token)


async def _viewer(scope: Scope, token: Annotated[str, Depends(calling_token)]) -> Viewer:
    return Viewer(scope, token)


ViewerDep = Annotated[Viewer, Depends(_viewer)]

router = APIRouter(include_in_schema=False)


SCHEDULE_POLL_AHEAD_S = 60  # the schedules page refreshes itself while a firing is this close, or its evaluation runs


def _page(name: str, **context) -> HTMLResponse:
    return HTMLResponse(TEMPLATES.get_template(name).render(**context))


def _when(t: float | None) -> str:
    return datetime.datetime.fromtimestamp(t, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S") if t else ""


@functools.cache
def _bounds(request: type) -> dict[str, dict]:
    """A request's JSON-schema bounds by field (``maximum``, ``minimum``; an optional field's from its
    number branch), built once per request type (a page asks every second while a job runs): a
    form's limits are the API's."""
    out = {}
    for name, prop in request.model_json_schema()["properties"].items():
        branches = prop.get("anyOf", [prop])
        out[name] = next((b for b in branches if "maximum" in b or "minimum" in b), prop)
    return out


def _time_unit(span_s: float) -> tuple[str, float]:
    """The unit a time axis over ``span_s`` seconds reads in, and its seconds: minutes up to 2 hours,
    hours up to 2 days, then days."""
    return ("minutes", 60.0) if span_s <= 7200 else ("hours", 3600.0) if span_s <= 172800 else ("days", 86400.0)


def _every(seconds: float) -> str:
    """An interval as a person reads it: 'every 1 day', 'every 6 h', 'every 90 min', 'every 45 s'."""
    for unit, size in (("day", 86400), ("h", 3600), ("min", 60)):
        if seconds >= size and seconds % size == 0:
            n = int(seconds // size)
            return f"every {n} {unit}{'s' if unit == 'day' and n > 1 else ''}"
    return f"every {seconds:g} s"


def _choices(catalog) -> dict:
    """What the forms offer: the names the server knows, and the training choices of their owners."""
    from training.config import PE_MODES, PRESETS, TOKENIZERS  # lazy: keeps start-up fast

    models = catalog.models()
    return {"models": [m["name"] for m in models], "dt_models": [m["name"] for m in models if m["kind"] == DT],
            "policies": catalog.registry.names() + [RANDOM], "datasets": catalog.dataset_names(),  # names: no dataset opened
            "variants": list(TOKENIZERS), "pes": list(PE_MODES), "presets": list(PRESETS),
            "inference_modes": list(INFERENCE_MODES)}


@router.get("/ui")
def dashboard() -> HTMLResponse:
    """The page itself holds no data: everything it shows is fetched with the token."""
    return _page("shell.html")


@router.get("/ui/static/app.js")
def script() -> FileResponse:
    return FileResponse(HERE / "static" / "app.js", media_type="text/javascript")


@router.get("/favicon.ico")
def favicon() -> FileResponse:
    """The dashboard's and the API docs' icon (an SVG: browsers take it under this name too)."""
    return FileResponse(HERE / "static" / "favicon.svg", media_type="image/svg+xml")


@router.get("/ui/fragments/models")
def models_fragment(scope: Scope, catalog: CatalogDep, store: StoreDep) -> HTMLResponse:
    evaluations = store.jobs("evaluation", state="succeeded", limit=10_000)
    models = []
    for m in catalog.models():
        mine = sorted((j for j in evaluations if j["params"]["request"]["model"] == m["name"]), key=lambda j: j["finished"] or 0)
        history = None
        if mine:
            t0 = mine[0]["finished"]
            unit, size = _time_unit(mine[-1]["finished"] - t0)
            xs = [(j["finished"] - t0) / size for j in mine]
            ys = [j["result"]["return_mean"] for j in mine]
            marks = [(x, y) for x, y, j in zip(xs, ys, mine) if j["schedule_id"]]
            history = charts.lines([(xs, ys, "return")], f"evaluations of {m['name']} (diamonds: scheduled)",
                                   f"{unit} since {_when(t0)} UTC", marks, ylabel="mean return")
        models.append({**m, "history": history})
    return _page("models.html", models=models)


@router.get("/ui/fragments/evaluations")
def evaluations_fragment(scope: Scope, store: StoreDep, catalog: CatalogDep, settings: SettingsDep) -> HTMLResponse:
    rows = [{**j, "model": j["params"]["request"]["model"], "request": j["params"]["request"], "created_text": _when(j["created"])}
            for j in store.jobs("evaluation", limit=200)]
    return _page("evaluations.html", evaluations=rows, can_write=scope == "write", choices=_choices(catalog),
                 active=any(r["state"] in ACTIVE for r in rows), max_episodes=settings.max_eval_episodes,
                 max_record=_bounds(EvaluationRequest)["record"]["maximum"])


@router.get("/ui/fragments/evaluations/{job_id}")
def evaluation_fragment(job_id: JobId, viewer: ViewerDep, store: StoreDep) -> HTMLResponse:
    job = store.job(job_id, "evaluation")
    if job is None:
        raise NotFound("no evaluation job with that id")
    e = {**job, "model": job["params"]["request"]["model"], "request": job["params"]["request"]}
    result = job["result"] or {}
    histogram = charts.histogram(result.get("returns", []), "per-episode returns", "return") if result else ""
    # a recording is a video (MP4) or, where no H.264 encoder was there, an animated GIF: shown as an image
    replays = [(k, MEDIA_TYPES.get(FilePath(name).suffix, "").startswith("video/"))
               for k, name in enumerate(result.get("recordings") or [])]
    return _page("evaluation.html", e=e, histogram=histogram, replays=replays,
                 may_change=viewer.may_change)


@router.get("/ui/fragments/datasets")
def datasets_fragment(scope: Scope, catalog: CatalogDep) -> HTMLResponse:
    return _page("datasets.html", datasets=catalog.datasets())


@router.get("/ui/fragments/datasets/{name}")
def dataset_fragment(name: Annotated[str, Path(pattern=NAME_PATTERN)], scope: Scope, catalog: CatalogDep) -> HTMLResponse:
    with reading("dataset", name):
        summary = catalog.dataset_summary(name)
        with catalog.open_dataset(name) as ds:
            returns, lengths = ds.episode_returns.tolist(), ds.episode_lengths.tolist()
            actions = cached_analysis(ds) if len(returns) else None  # none of an empty dataset (a rollout just begun)
    return _page("dataset.html", d=summary, returns=charts.histogram(returns, "episode returns", "return"),
                 lengths=charts.histogram(lengths, "episode lengths", "steps"), actions=actions)


def _progress_text(job: dict) -> str:
    p = job["result"] or job["progress"] or {}
    if job["kind"] == "rollout":
        written, committed, asked = max(p.get("steps_written", 0), p.get("steps", 0)), p.get("steps", 0), job["params"]["request"]["steps"]
        if committed >= asked:  # episodes end whole, so a rollout commits a few steps more than it was asked for
            return f"{committed} steps committed in {p.get('episodes', 0)} whole episodes ({asked} asked for)"
        return f"{written} of {asked} steps written, {committed} committed, {p.get('episodes', 0)} episodes"
    metrics = p.get("metrics", p)
    if "step" in metrics:
        return f"step {metrics['step']} / {metrics.get('total_steps', '?')}, loss {metrics.get('loss', float('nan')):.3f}"
    return ""


@router.get("/ui/fragments/jobs")
def jobs_fragment(viewer: ViewerDep, store: StoreDep, settings: SettingsDep, catalog: CatalogDep) -> HTMLResponse:
    from training.train import LOSS_CURVE, read_curve  # lazy: keeps start-up fast

    groups, active, drawn = [], False, set()
    for kind, key in (("rollout", "dataset"), ("training", "name")):
        rows = []
        for j in store.jobs(kind, limit=50):  # newest first
            curve = None
            if kind == "training" and j["params"]["name"] not in drawn:
                # a model's curve is its newest job's: an older job of the name (failed, or resumed by that one) drew
                # the run now in the name's directory, not its own
                drawn.add(j["params"]["name"])
                path = settings.home / "models" / j["params"]["name"] / LOSS_CURVE
                if path.is_file():
                    points = read_curve(path)
                    curve = charts.lines([([p["step"] for p in points], [p["loss"] for p in points], "loss")],
                                         f"loss of {j['params']['name']}", "step", ylabel="loss")
            bar = None
            if kind == "rollout":
                p, target = j["result"] or j["progress"] or {}, j["params"]["request"]["steps"]
                bar = {"written": min(100.0, 100 * max(p.get("steps_written", 0), p.get("steps", 0)) / target),
                       "committed": min(100.0, 100 * p.get("steps", 0) / target)}
            rows.append({**j, "name": j["params"]["request"].get(key) or j["params"].get(key), "progress_text": _progress_text(j),
                         "curve": curve, "bar": bar, "continuable": kind == "rollout" and continuable(store, catalog, j)})
            active |= j["state"] in ACTIVE
        groups.append((kind, rows))
    bounds = _bounds(RolloutRequest)  # the request's own bounds, then the server's settings
    return _page("jobs.html", groups=groups, can_write=viewer.can_write, may_change=viewer.may_change, active=active,
                 choices=_choices(catalog),
                 max_workers=settings.max_rollout_workers, max_steps=settings.max_rollout_steps,
                 max_envs=min(settings.max_envs_per_request, bounds["envs_per_worker"]["maximum"]),
                 max_seed=bounds["seed"]["maximum"])


@router.get("/ui/fragments/schedules")
def schedules_fragment(viewer: ViewerDep, store: StoreDep, scheduler: SchedulerDep, catalog: CatalogDep,
                       settings: SettingsDep) -> HTMLResponse:
    from services.api.routes.schedules import schedule_view

    rows = []
    for s in store.schedules():
        v = schedule_view(store, scheduler, s)
        rows.append({**v, "next_text": _when(v["next_run"]), "created_text": _when(v["created"]),
                     "last": v["runs"][0] if v["runs"] else None,
                     "every_text": _every(v["interval_s"]) if v.get("interval_s") else "", "owner": s["owner"]})
    soon = time.time() + SCHEDULE_POLL_AHEAD_S
    active = any((r["last"] and r["last"]["state"] in ACTIVE) or (r["next_run"] is not None and r["next_run"] <= soon) for r in rows)
    return _page("schedules.html", schedules=rows, can_write=viewer.can_write, may_change=viewer.may_change,
                 choices=_choices(catalog), active=active, max_episodes=settings.max_eval_episodes,
                 min_interval=settings.min_schedule_interval_s, max_interval=_bounds(ScheduleRequest)["interval_s"]["maximum"])


@router.get("/ui/fragments/attention")
def attention_fragment(scope: Scope, store: StoreDep, catalog: CatalogDep) -> HTMLResponse:
    rows = []
    for j in store.jobs("analysis", limit=100):
        result = j["result"] or {}
        rows.append({**j, "request": j["params"]["request"],
                     "rollout": list(zip(result.get("types", []), (result.get("rollout") or {}).get("values", [])))})
    return _page("attention.html", analyses=rows, can_write=scope == "write", choices=_choices(catalog),
                 max_episodes=_bounds(AnalysisRequest)["episodes"]["maximum"],
                 active=any(r["state"] in ACTIVE for r in rows))


@router.get("/ui/fragments/attention/{job_id}")
def analysis_fragment(job_id: JobId, scope: Scope, store: StoreDep) -> HTMLResponse:
    job = store.job(job_id, "analysis")
    if job is None:
        raise NotFound("no analysis job with that id")
    files = (job["result"] or {}).get("files", [])
    figures = [f for f in files if f.endswith(".png")]
    return _page("analysis.html", a={**job, "request": job["params"]["request"]}, figures=figures)
