"""Server jobs: rollouts, trainings, evaluations and attention analyses, each run in its own Ray actor.

The job functions (``rollout_job``, ``training_job``, ``evaluation_job``) are plain functions of
their parameters, a ``report(progress)`` callback and a ``stop()`` test; ``JobActor`` runs one
of them in a separate worker process, so a job that crashes (or is killed) takes down only that
process. ``JobManager`` keeps the queue: it starts queued jobs up to ``max_running_jobs``, reads
the running jobs' progress into the store (one ``ray.wait`` over the progress calls in flight, at
most one per job) and records how each job ended.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import traceback
from pathlib import Path
from typing import Callable

import ray

from services.errors import describe, relative_to_home
from services.store import Store

log = logging.getLogger(__name__)

# --- the job functions (run inside the job's actor) --------------------------------------------
def rollout_job(p: dict, report: Callable[[dict], None], stop: Callable[[], bool]) -> dict:
    from workers.policy_registry import PolicyRegistry
    from workers.rollout import RolloutConfig, roll_out

    stop_event = threading.Event()
    knobs = {k: v for k, v in p["request"].items() if k != "dataset"}  # RolloutRequest's fields are the factory's
    config = RolloutConfig.from_knobs(out=p["out"], address=p.get("ray_address"), continues=bool(p.get("continues")), **knobs)

    def on_progress(progress) -> None:
        report(progress.to_json())
        if stop():
            stop_event.set()

    progress = roll_out(config, on_progress=on_progress, stop=stop_event, registry=PolicyRegistry(p.get("registry")))
    return {**progress.to_json(), "dataset": p["dataset"]}


def training_job(p: dict, report: Callable[[dict], None], stop: Callable[[], bool]) -> dict:
    import torch

    from datasets import TrajectoryDataset
    from training.train import config_from_json, config_to_json, train

    if p.get("threads"):
        torch.set_num_threads(p["threads"])
    config = config_from_json(p["config"])  # exactly the config the request was validated as
    with TrajectoryDataset.open(Path(p["data"]), verify_checksums=True) as dataset:
        metrics = train(config, dataset, Path(p["out"]), resume=bool(p.get("resume")), progress=False, on_step=report, stop=stop)
    return {"metrics": metrics, "config": config_to_json(config), "model": p["name"], "stopped": bool(metrics.get("stopped"))}


def evaluation_job(p: dict, report: Callable[[dict], None], stop: Callable[[], bool]) -> dict:
    from services.policy_factory import PolicySource
    from workers.evaluation import evaluate_parallel

    source = PolicySource(**p["source"])
    report({"episodes": p["episodes"], "state": "playing"})
    record = int(p.get("record") or 0)
    result = evaluate_parallel(source, p["episodes"], seed=p["seed"], workers=p["workers"], num_envs=p["envs"], record=record)
    out = {**result.to_json(), **p["facts"], "seed": p["seed"]}
    if record:
        from workers.replay import write_recordings

        report({"episodes": p["episodes"], "state": "writing videos"})
        out["recordings"] = write_recordings(result.recordings, Path(p["recordings_dir"]))  # file names only
    return out


def analysis_job(p: dict, report: Callable[[dict], None], stop: Callable[[], bool]) -> dict:
    from training.attention_figures import AttentionConfig, analyse
    from workers.evaluation import evaluate

    report({"episodes": p["episodes"], "state": "playing and analysing"})
    summary = analyse(AttentionConfig(Path(p["run_dir"]), p["model"], Path(p["out"]), p["target_rtg"], episodes=p["episodes"],
                                      seed=p["seed"], heatmap_steps=p["heatmap_steps"]), play=evaluate)
    files = sorted(str(f.relative_to(p["out"])) for f in Path(p["out"]).rglob("*") if f.is_file())
    return {**summary, "files": files}


JOB_FUNCTIONS = {"rollout": rollout_job, "training": training_job, "evaluation": evaluation_job, "analysis": analysis_job}
COOPERATIVE = {"rollout", "training"}  # stop() is honoured (whole episodes / a checkpoint kept); others are killed


class JobActor:
    """One job in one worker process. Threaded, so ``progress`` and ``cancel`` answer while ``run`` works."""

    def __init__(self):
        self._progress: dict | None = None
        self._stop = threading.Event()

    def run(self, kind: str, params: dict) -> dict:
        import logging as _logging

        _logging.basicConfig(level=_logging.INFO)
        return JOB_FUNCTIONS[kind](params, self._report, self._stop.is_set)

    def _report(self, progress: dict) -> None:
        self._progress = dict(progress)

    def progress(self) -> dict | None:
        return self._progress

    def cancel(self) -> None:
        self._stop.set()


@dataclasses.dataclass
class _Running:
    actor: object
    result_ref: object
    kind: str
    cancelled: bool = False
    stop_by: float | None = None  # a cooperative job asked to stop is killed if still running then (monotonic)
    progress_ref: object = None  # the progress call in flight, if any
    progress: dict | None = None  # the latest progress read


class JobManager:
    def __init__(self, store: Store, *, max_running: int, poll_s: float, actor_options: Callable[[str, dict], dict] | None = None,
                 on_finished: Callable[[dict, dict], None] | None = None, on_success: Callable[[dict, dict], None] | None = None,
                 home: Path | None = None, cancel_grace_s: float = 120.0):
        self.store = store
        self.cancel_grace_s = cancel_grace_s  # how long a cancelled cooperative job may take to stop before it is killed
        self.home = Path(home) if home is not None else Path.cwd()  # errors name files relative to it
        self.max_running = max_running
        self.poll_s = poll_s
        self.actor_options = actor_options or (lambda kind, params: {})
        self.on_finished = on_finished
        self.on_success = on_success  # runs before a job is marked succeeded (a training registers its model)
        self._running: dict[str, _Running] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="corridor-jobs", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, kind: str, params: dict, schedule_id: str | None = None, owner: str | None = None) -> str:
        job_id = self.store.add_job(kind, params, schedule_id, owner)
        self._wake.set()
        return job_id

    def cancel(self, job_id: str) -> dict:
        """A queued job is cancelled at once (and ``on_finished`` runs for it, as for any job that
        ends: a resumed training's name is freed); a running one is asked to stop (a rollout or a
        training, killed if it has not stopped ``cancel_grace_s`` later), or killed."""
        never_started = False
        with self._lock:
            running = self._running.get(job_id)
            if running is None:
                never_started = self.store.finish_job(job_id, "cancelled", error="cancelled before it started")
            else:
                running.cancelled = True
                if running.kind in COOPERATIVE:
                    running.actor.cancel.remote()
                    if running.stop_by is None:  # the first cancel sets the deadline; another does not put it off
                        running.stop_by = time.monotonic() + self.cancel_grace_s
                else:
                    ray.kill(running.actor, no_restart=True)
        if never_started:
            self._after(job_id)
        self._wake.set()
        return self.store.job(job_id)

    def close(self, grace_s: float = 30.0) -> None:
        """Server shutdown: stop dispatching; ask cooperative jobs to stop (a rollout commits its
        whole episodes, a training writes a checkpoint) and wait up to ``grace_s`` for them; each
        is recorded as interrupted, with what it had done."""
        self._closing.set()
        self._wake.set()
        self._thread.join(timeout=10)
        with self._lock:
            running = dict(self._running)
            self._running.clear()
        for r in running.values():
            if r.kind in COOPERATIVE:
                r.actor.cancel.remote()
        refs = {r.result_ref: job_id for job_id, r in running.items() if r.kind in COOPERATIVE}
        ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=grace_s) if refs else ([], [])
        for job_id, r in running.items():
            result, note = None, "the server shut down while this job was running"
            if r.result_ref in ready:
                try:
                    result = ray.get(r.result_ref)
                    note += "; it stopped cleanly (committed work kept)"
                except Exception as exc:  # noqa: BLE001 - whatever it was, the job is recorded with it
                    note += f"; stopping it failed: {_first_line(exc)}"
                    log.warning("job %s: stopping it at shutdown failed: %s", job_id, _first_line(exc))
            self.store.finish_job(job_id, "interrupted", error=note, result=result, progress=result)
            self._kill(job_id, r)

    @property
    def running(self) -> int:
        return len(self._running)

    # --- the loop --------------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._closing.is_set():
            try:
                self._start_queued()
                self._poll()
            except Exception:  # noqa: BLE001 - the store or Ray failing, not one job (those are caught per job): the loop goes on
                log.exception("job loop: reading the queue or polling the running jobs failed")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _start_queued(self) -> None:
        with self._lock:
            free = self.max_running - len(self._running)
            if free <= 0 or self._closing.is_set():
                return
            queued = [j for j in self.store.jobs(state="queued", limit=1000)][::-1][:free]  # oldest first
            for job in queued:
                try:
                    options = {"num_cpus": 0, "max_concurrency": 4, "max_restarts": 0, **self.actor_options(job["kind"], job["params"])}
                    actor = ray.remote(JobActor).options(**options).remote()
                    ref = actor.run.remote(job["kind"], job["params"])
                except Exception as exc:  # noqa: BLE001 - a job that cannot start fails alone, and is not retried each poll
                    log.exception("job %s (%s) could not start", job["id"], job["kind"])
                    error = f"it could not start: {relative_to_home(describe(exc), self.home)}"
                    self.store.finish_job(job["id"], "failed", error=error)
                    continue
                self._running[job["id"]] = _Running(actor, ref, job["kind"])
                self.store.update_job(job["id"], state="running", started=time.time())
                log.info("job %s (%s) started", job["id"], job["kind"])

    def _poll(self) -> None:
        """Which running jobs have ended (their results, at once), then the progress of all of them:
        one progress call in flight per job (an actor still starting, or busy, is not asked again
        until it answers), and one ``ray.wait`` over those calls, for at most ``poll_s`` (an answer
        not in yet is read at a later poll); a job that has ended is finished with its last progress."""
        with self._lock:
            items = list(self._running.items())
        if not items:
            return
        ended, _ = ray.wait([r.result_ref for _, r in items], num_returns=len(items), timeout=0)
        for _, running in items:
            if running.progress_ref is None:
                running.progress_ref = running.actor.progress.remote()
        asked = {running.progress_ref: (job_id, running) for job_id, running in items}
        answered, _ = ray.wait(list(asked), num_returns=len(asked), timeout=self.poll_s)
        for ref in answered:
            job_id, running = asked[ref]
            running.progress_ref = None
            try:
                progress = ray.get(ref)
            except ray.exceptions.RayError as exc:  # a dead actor has no progress; its result says why
                log.debug("job %s: no progress (%s)", job_id, _first_line(exc))
                continue
            if progress is not None and progress != running.progress:
                running.progress = progress
                self.store.update_job(job_id, progress=progress)
        ended = set(ended)
        for job_id, running in items:
            if running.result_ref in ended:
                self._finish(job_id, running, running.progress)
            elif running.stop_by is not None and time.monotonic() > running.stop_by:
                log.warning("job %s was cancelled %.0f s ago and has not stopped: killing it", job_id, self.cancel_grace_s)
                running.stop_by = None  # its result, an error now, ends it at a later poll
                self._kill(job_id, running)

    def _finish(self, job_id: str, running: _Running, progress: dict | None) -> None:
        try:
            result = ray.get(running.result_ref)
            # a cancel once acknowledged is honoured, even if the job then finished before it noticed:
            # no model registered, the job recorded as cancelled (with what it had done)
            cancelled = running.cancelled or bool(result.get("cancelled") or result.get("stopped"))
            if not cancelled and self.on_success is not None:
                self.on_success(self.store.job(job_id), result)
            self.store.finish_job(job_id, "cancelled" if cancelled else "succeeded", result=result, progress=progress)
        except ray.exceptions.RayActorError as exc:
            if running.cancelled:
                self.store.finish_job(job_id, "cancelled", error="cancelled: the job's process was stopped", progress=progress)
            else:
                self.store.finish_job(job_id, "failed", error=f"the job's process died: {_first_line(exc)}", progress=progress)
        except ray.exceptions.RayTaskError as exc:
            cause = exc.cause if getattr(exc, "cause", None) is not None else exc
            self.store.finish_job(job_id, "failed", error=relative_to_home(describe(cause), self.home), progress=progress)
            log.warning("job %s failed: %s", job_id, "".join(traceback.format_exception_only(type(cause), cause)).strip())
        except Exception as exc:  # noqa: BLE001 - any other Ray or registration error still ends the job
            self.store.finish_job(job_id, "failed", error=relative_to_home(describe(exc), self.home), progress=progress)
            log.exception("job %s", job_id)
        finally:
            with self._lock:
                self._running.pop(job_id, None)
            self._kill(job_id, running)
        self._after(job_id)
        self._wake.set()

    def _after(self, job_id: str) -> None:
        """``on_finished`` for a job that has just ended (its failure is logged, never raised)."""
        job = self.store.job(job_id)
        if self.on_finished is not None and job is not None:
            try:
                self.on_finished(job, job.get("result") or {})
            except Exception:  # noqa: BLE001
                log.exception("after job %s", job_id)

    @staticmethod
    def _kill(job_id: str, running: _Running) -> None:
        """The job's actor goes (it may be gone already: a killed process, Ray shut down)."""
        try:
            ray.kill(running.actor, no_restart=True)
        except Exception as exc:  # noqa: BLE001 - the job's end is recorded whatever Ray says here
            log.debug("job %s: its actor could not be killed (%s)", job_id, _first_line(exc))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__
