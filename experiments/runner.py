"""Running an experiment: train and evaluate every (variant, PE, seed) of a plan, resumably.

Two folders. ``runs_dir`` holds checkpoints (large, never committed): a run stopped in the middle
resumes from its last checkpoint. ``results_dir`` (``results/<experiment>/``, committed) holds one
small JSON per finished run: its config, the dataset's manifest hash and recipe, its evaluations
(returns, lengths, outcomes and engine seeds of every episode, at each target return-to-go), the
machine, precision and wall times, the node it ran on, the checkpoint's SHA-256 and its loss curve.
The report is built from those files alone (``experiments.report``).

Runs go seed-major (one seed of every combination before a second of any; ``combos`` picks a
subset of the plan's combinations and their order), and every model is evaluated on the same
seeded episodes, so any two runs compare pair by pair.

One run -- training plus its evaluations -- is one unit of work (``train_and_evaluate``), and it
can run three ways; the driver alone writes result files, so ``results/`` fills the same way:

- in this process, one run after another (``parallel=1``, no ``address``): SIGINT/SIGTERM stop
  the run with a checkpoint, and the same command continues it;
- as Ray tasks (``parallel=N`` on an embedded Ray, or ``address`` to join a cluster), each asking
  for ``threads`` CPUs (and ``gpus_per_run`` GPUs: a fraction packs runs on one GPU). A task
  whose worker or node dies is retried by Ray (``MAX_RETRIES``); it resumes from its checkpoint
  where ``runs_dir`` is storage every node shares, and trains again from the start otherwise.
  SIGINT/SIGTERM write ``runs_dir/STOP``: running tasks that see it checkpoint and return.

Every check of the request comes first, before any work (``prepare_experiment``: the dataset
and its recipe, the result files and reference rows already there against this request, the
teacher); ``run_experiment`` then does the work. What runs a plan holds and what their result
files say (names, targets, step costs, whether they match a request) is ``experiments.runs``,
which the status and the report read too.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import socket
import time
from pathlib import Path
from typing import Callable

from datasets.writer import sha256_of
from experiments.recipes import ExperimentPlan
from experiments.runs import (PROGRESS_FILE, ResultRequest, RunSpec, check_result, is_done, planned_runs, read_reference,
                              read_result)

log = logging.getLogger(__name__)

CURVE_EVERY = 10  # loss curve points kept in a result file
PROGRESS_EVERY_S = 10.0
STOP_FILE = "STOP"  # in runs_dir: Ray tasks that see it checkpoint and return
MAX_RETRIES = 3  # Ray retries of a run whose worker process or node died
STOP_GRACE_S = 120.0  # after a stop request, how long running tasks get to checkpoint before they are cancelled


RUN_MEMORY_BYTES = 4 * 1024**3  # a cpu-preset run on a 100k-step regime: ~2.8 GB of frames in memory, the model, evaluation


class ClusterCannotRun(ValueError):
    """The Ray cluster joined cannot run the request as asked (fewer GPUs than ``gpus_per_run``):
    a bad input, though only found once the cluster is joined."""


def default_parallel() -> int:
    """Runs at once on this machine: one per core, each with one torch thread, as memory allows. On
    2 Sapphire Rapids cores two 1-thread runs made 6 % (Baseline) to 19 % (M-SAT) more steps per
    second in all than one 2-thread run (README, "Experiments and results")."""
    import psutil

    cores = len(os.sched_getaffinity(0))
    return max(1, min(cores, psutil.virtual_memory().available // RUN_MEMORY_BYTES))


@dataclasses.dataclass(frozen=True)
class RunnerConfig:
    plan: ExperimentPlan
    data: Path
    runs_dir: Path
    """checkpoints (not committed)"""
    results_dir: Path
    """one JSON per finished run, and the report (committed)"""
    preset: str = "cpu"
    episodes: int = 100
    eval_workers: int = 2
    envs: int = 8
    teacher: str | None = "deadly-corridor-appo"
    registry: Path | None = None
    max_seeds: int | None = None
    """run at most this many seeds now (the plan's count is still what the report counts against)"""
    checkpoint_every: float = 300.0
    combos: tuple[tuple[str, str], ...] | None = None
    """run only these of the plan's (variant, pe) combinations, in this order (default: the plan's)"""
    parallel: int = 1
    """runs at once: 1 runs them one by one in this process; more run as Ray tasks (the CLI's default: ``default_parallel()``)"""
    address: str | None = None
    """a Ray cluster to run on (each run one task); None: this machine"""
    threads: int | None = None
    """torch threads (and Ray CPUs) per run; default: this machine's cores / parallel, at least 1"""
    gpus_per_run: float = 0.0
    """GPUs each Ray task asks for (a fraction packs runs on one GPU); 0 trains on CPU"""

    def __post_init__(self) -> None:
        for flag, value in (("--episodes", self.episodes), ("--envs", self.envs), ("--eval-workers", self.eval_workers)):
            if value < 1:
                raise ValueError(f"{flag} must be >= 1, got {value}")
        if self.parallel < 1:
            raise ValueError(f"parallel must be >= 1, got {self.parallel}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if not 0 <= self.gpus_per_run <= 8:
            raise ValueError(f"gpus-per-run must be between 0 and 8, got {self.gpus_per_run}")
        if self.gpus_per_run and not self.uses_ray:
            raise ValueError("gpus-per-run needs Ray: pass --parallel N (N > 1) or --address")
        if self.max_seeds is not None and self.max_seeds < 1:
            raise ValueError(f"max-seeds must be >= 1, got {self.max_seeds}")
        if self.combos is not None:
            unknown = [c for c in self.combos if c not in self.plan.combos]
            if unknown or not self.combos:
                valid = ", ".join(f"{v}/{p}" for v, p in self.plan.combos)
                raise ValueError(f"experiment {self.plan.name!r} has no combination "
                                 f"{', '.join(f'{v}/{p}' for v, p in unknown) or '(none given)'}; its combinations are {valid}")

    @property
    def uses_ray(self) -> bool:
        return self.parallel > 1 or self.address is not None

    @property
    def threads_per_run(self) -> int:
        if self.threads is not None:
            return self.threads
        if self.address is not None:
            return 1  # a cluster's nodes pack one 1-thread run per CPU
        return max(1, len(os.sched_getaffinity(0)) // self.parallel)


def write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


# --------------------------------------------------------------------------- one run


@dataclasses.dataclass(frozen=True)
class RunJob:
    """Everything one run needs, picklable: it travels to a Ray task as it is."""
    spec: RunSpec
    plan: ExperimentPlan
    data: Path
    run_dir: Path
    stop_file: Path
    preset: str
    episodes: int
    eval_workers: int
    envs: int
    checkpoint_every: float
    threads: int | None
    data_facts: dict
    previous: dict | None
    """the run's result file so far (evaluations at some targets), or None"""
    handle_signals: bool = False


def code_version() -> dict | None:
    """The commit of the code that made a result (and whether its tree had changes), where it runs from a git checkout."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if commit.returncode != 0:
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


def _where() -> dict:
    node = {"host": socket.gethostname()}
    try:
        import ray

        if ray.is_initialized():
            node["ray_node_id"] = ray.get_runtime_context().get_node_id()
    except ImportError:  # pragma: no cover - ray is a dependency
        pass
    return node


def train_and_evaluate(job: RunJob, on_event: Callable[[str], None] | None = None) -> dict:
    """Train one run (resuming its checkpoint if there is one) and evaluate it at every target it
    lacks. Returns ``{"result": ..., "stopped": bool, "events": [...]}``; ``result`` is None when the
    run stopped before training ended. Writes only under ``job.run_dir``."""
    import torch

    from datasets import TrajectoryDataset
    from training.config import preset_config
    from training.dt_player import DecisionTransformerSource
    from training.train import config_to_json, read_curve
    from training.train import train
    from workers.evaluation import evaluate_parallel

    events: list[str] = []

    def say(msg: str) -> None:
        events.append(msg)
        if on_event is not None:
            on_event(msg)

    if job.threads:
        torch.set_num_threads(job.threads)
    spec, run_dir = job.spec, job.run_dir
    where = _where()
    cfg = preset_config(job.preset, variant=spec.variant, pe=spec.pe, seed=spec.seed, **dict(job.plan.overrides))
    result = job.previous
    with TrajectoryDataset.open(job.data) as dataset:
        digest = dataset.manifest.sha256()
        if digest != job.data_facts["manifest_sha256"]:
            raise ValueError(f"{job.data} on {where['host']} has manifest sha256 {digest}, the experiment's dataset "
                             f"{job.data_facts['manifest_sha256']}: every node needs the same dataset at that path")
        if result is None:
            t0 = time.perf_counter()
            finished = (run_dir / "metrics.json").is_file()
            if not finished:
                resume = (run_dir / "model.pt").is_file()
                say(f"{spec.name}: {'resuming' if resume else 'training'} on {where['host']}")
                run_dir.mkdir(parents=True, exist_ok=True)
                progress = _ProgressFile(run_dir / PROGRESS_FILE, where)
                metrics = train(cfg, dataset, run_dir, resume=resume, progress=False, on_step=progress.update,
                                stop=job.stop_file.exists, checkpoint_every=job.checkpoint_every,
                                handle_signals=job.handle_signals)
                progress.update(metrics, final=True)
                if metrics.get("stopped"):
                    say(f"{spec.name}: stopped at step {metrics['step']}; run the same command to resume")
                    return {"result": None, "stopped": True, "step": metrics["step"], "events": events}
            metrics = json.loads((run_dir / "metrics.json").read_text())
            requested_groups = cfg.model.groups
            if metrics.get("groups"):  # 'auto' groups as training resolved them from the dataset
                cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, groups=tuple(map(tuple, metrics["groups"]))))
            curve = read_curve(run_dir / "losses.csv")
            result = {
                "experiment": job.plan.name, "run": spec.name, "variant": spec.variant, "pe": spec.pe, "train_seed": spec.seed,
                "preset": job.preset, "config": config_to_json(cfg), "dataset": job.data_facts,
                "machine": metrics.get("machine"), "precision": metrics.get("precision"),
                "train_wall_s": metrics.get("wall_s"), "train_cpu_s": metrics.get("cpu_s"), "final_loss": metrics.get("loss"),
                "checkpoint_sha256": sha256_of(run_dir / "model.pt"),
                "curve": [[r["step"], round(r["loss"], 5)] for r in curve if r["step"] % CURVE_EVERY == 0 or r is curve[-1]],
                "evaluations": {}, "node": where, "code": code_version(),
            }
            if requested_groups is not None:
                result["groups_requested"] = requested_groups if isinstance(requested_groups, str) else [list(g) for g in requested_groups]
            if not finished:
                result["train_session_s"] = time.perf_counter() - t0
    for label, target in spec.targets:
        if label in result["evaluations"]:
            continue
        if job.stop_file.exists():
            return {"result": result, "stopped": True, "events": events}
        t0 = time.perf_counter()
        ev = evaluate_parallel(DecisionTransformerSource(str(run_dir), target, seed=0), job.episodes, seed=0,
                               workers=job.eval_workers, num_envs=job.envs).to_json()
        result["evaluations"][label] = {**ev, "target_rtg": target, "wall_s": time.perf_counter() - t0}
        say(f"{spec.name}: target {label} ({target:.2f}): return {ev['return_mean']:.2f} ± {ev['return_std']:.2f}, "
            f"vest {ev['vest_rate']:.0%}")
    return {"result": result, "stopped": False, "events": events}


class _ProgressFile:
    """``progress.json`` in a run's folder: its step, total and rate, for ``experiment status``."""

    def __init__(self, path: Path, where: dict):
        self.path, self.where, self.last = path, where, 0.0

    def update(self, metrics: dict, final: bool = False) -> None:
        now = time.time()
        if not final and now - self.last < PROGRESS_EVERY_S:
            return
        self.last = now
        write_json(self.path, {"step": metrics.get("step"), "total_steps": metrics.get("total_steps"),
                               "steps_per_second": metrics.get("steps_per_second"),
                               "cpu_seconds_per_step": metrics.get("cpu_seconds_per_step"), "updated": now, "node": self.where,
                               "pid": os.getpid(), "stopped": bool(metrics.get("stopped")), "final": final})


# --------------------------------------------------------------------------- the driver


@dataclasses.dataclass(frozen=True)
class PreparedExperiment:
    """What ``prepare_experiment`` found, every check passed: the dataset's facts, the runs already
    done, the runs to do and the reference rows still to play."""
    data_facts: dict
    done: tuple[str, ...]
    jobs: tuple[RunJob, ...]
    references: tuple[tuple[str, str], ...]
    """(label, policy) of each reference row to play: ('random', 'random'), ('teacher', NAME)"""


def prepare_experiment(config: RunnerConfig) -> PreparedExperiment:
    """Every check of a request before any work starts; ValueError naming what is wrong.

    The dataset must pass its checksums and come from the plan's regime: the study needs its data
    made by the recipe (``corridor experiment data REGIME``), so a dataset whose manifest records
    no recipe is refused too. Every result file the plan already has must have been made by this
    request (``experiments.runs.check_result``: experiment, dataset manifest, preset, config,
    evaluation episodes), and so must every reference row (episodes, policy); a teacher row still
    to play needs a policy that loads."""
    from datasets import TrajectoryDataset
    from training.config import preset_config
    from training.dt_player import resolve_target_rtg

    plan = config.plan
    with TrajectoryDataset.open(config.data, verify_checksums=True) as dataset:
        manifest_hash = dataset.manifest.sha256()
        recipe = dataset.manifest.extra.get("recipe")
        if not recipe:
            raise ValueError(f"{config.data} records no recipe in its manifest: experiment {plan.name!r} needs the dataset of "
                             f"regime {plan.regime!r} (`corridor experiment data {plan.regime} --out DIR`)")
        if recipe.get("regime") != plan.regime:
            raise ValueError(f"{config.data} was made by regime {recipe.get('regime')!r}; experiment {plan.name!r} needs {plan.regime!r}")
        best, _ = resolve_target_rtg("auto", float(dataset.episode_returns.max()))
        data_facts = {"manifest_sha256": manifest_hash, "recipe": recipe, "steps": dataset.num_steps,
                      "episodes": dataset.num_episodes, "best_return": best,
                      "return_mean": float(dataset.episode_returns.mean())}
    request = ResultRequest(experiment=plan.name, preset=config.preset, overrides=plan.overrides,
                            manifest_sha256=manifest_hash, episodes=config.episodes)
    previous = {}
    for spec in planned_runs(plan, best):  # every run of the plan, not only the ones asked for now: all are reported
        path = config.results_dir / "runs" / f"{spec.name}.json"
        if path.is_file():
            previous[spec.name] = read_result(path)
            check_result(path, previous[spec.name], spec, request)
    references = _reference_rows_to_play(config)
    done, jobs = [], []
    for spec in planned_runs(plan, best, config.combos, config.max_seeds):
        if is_done(previous.get(spec.name), spec):
            done.append(spec.name)
            continue
        preset_config(config.preset, variant=spec.variant, pe=spec.pe, seed=spec.seed, **dict(plan.overrides))  # fits the preset?
        jobs.append(RunJob(spec=spec, plan=plan, data=Path(config.data).resolve(), run_dir=Path(config.runs_dir).resolve() / spec.name,
                           stop_file=Path(config.runs_dir).resolve() / STOP_FILE, preset=config.preset, episodes=config.episodes,
                           eval_workers=config.eval_workers, envs=config.envs, checkpoint_every=config.checkpoint_every,
                           threads=config.threads_per_run if config.uses_ray or config.threads else None,
                           data_facts=data_facts, previous=previous.get(spec.name), handle_signals=not config.uses_ray))
    return PreparedExperiment(data_facts=data_facts, done=tuple(done), jobs=tuple(jobs), references=references)


def run_experiment(config: RunnerConfig, on_event: Callable[[str], None] = log.info,
                   prepared: PreparedExperiment | None = None) -> dict:
    """Every missing run of the plan; returns ``{"done": [...], "failed": {name: error}, "stopped": bool}``.
    ``prepared``: what ``prepare_experiment(config)`` returned (it is called here when not given)."""
    prepared = prepared or prepare_experiment(config)
    for name in prepared.done:
        on_event(f"{name}: already done")
    _play_reference_rows(config, prepared, on_event)
    jobs = list(prepared.jobs)
    outcome = {"done": [], "failed": {}, "stopped": False}
    if not jobs:
        return outcome
    Path(config.runs_dir).mkdir(parents=True, exist_ok=True)
    (Path(config.runs_dir) / STOP_FILE).unlink(missing_ok=True)

    def land(job: RunJob, out: dict) -> None:
        if out["result"] is not None:
            write_json(config.results_dir / "runs" / f"{job.spec.name}.json", out["result"])
        if out["stopped"]:
            outcome["stopped"] = True
        elif out["result"] is not None:
            outcome["done"].append(job.spec.name)

    if not config.uses_ray:
        for job in jobs:
            land(job, train_and_evaluate(job, on_event))
            if outcome["stopped"]:
                break
        return outcome
    _run_on_ray(config, jobs, land, outcome, on_event)
    return outcome


def _run_on_ray(config: RunnerConfig, jobs: list[RunJob], land, outcome: dict, on_event) -> None:
    import ray

    from workers.rollout import ensure_ray

    started = ensure_ray(config.address)
    stop_file = Path(config.runs_dir) / STOP_FILE
    stop_requested: list[float] = []

    def request_stop(signum, _frame) -> None:
        if not stop_requested:
            on_event(f"{signal.Signals(signum).name}: asking the running runs to checkpoint and stop")
            stop_file.touch()
            stop_requested.append(time.monotonic())

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        gpus = ray.cluster_resources().get("GPU", 0)
        if config.gpus_per_run > gpus:  # Ray would hold every run for GPUs that never come
            raise ClusterCannotRun(f"gpus-per-run {config.gpus_per_run:g}, but the Ray cluster has {gpus:g} GPU(s)"
                             f"{f' ({config.address})' if config.address else ' here'}; pass --gpus-per-run 0 or a cluster with GPUs")
        task = ray.remote(train_and_evaluate).options(
            num_cpus=config.threads_per_run, num_gpus=config.gpus_per_run, max_retries=MAX_RETRIES, retry_exceptions=False)
        pending = {}
        for job in jobs:
            pending[task.remote(job)] = job
        on_event(f"{len(jobs)} runs submitted, {config.threads_per_run} CPU(s)"
                 f"{f' and {config.gpus_per_run:g} GPU' if config.gpus_per_run else ''} each"
                 f"{f', on {config.address}' if config.address else f', {config.parallel} at once'}")
        cancelled = False
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            if stop_requested and not cancelled and time.monotonic() - stop_requested[0] > STOP_GRACE_S:
                for ref in pending:
                    ray.cancel(ref)
                cancelled = True
            for ref in ready:
                job = pending.pop(ref)
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the run's own error, or its retries spent on dead workers or nodes
                    if stop_requested:
                        outcome["stopped"] = True
                        continue
                    outcome["failed"][job.spec.name] = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
                    on_event(f"{job.spec.name}: failed: {outcome['failed'][job.spec.name]}")
                    continue
                for msg in out["events"]:
                    on_event(msg)
                land(job, out)
            if stop_requested and not pending:
                outcome["stopped"] = True
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        stop_file.unlink(missing_ok=True)
        if started:
            ray.shutdown()


def _reference_rows_to_play(config: RunnerConfig) -> tuple[tuple[str, str], ...]:
    """The reference rows not played yet. A row already there (committed, for the results) is kept
    only if it played the same number of episodes with the same policy; else the request is refused
    rather than the row overwritten. A teacher still to play must load (unknown, malformed or
    altered policies are refused here)."""
    from workers.policy_registry import PolicyRegistry

    rows = {"random": "random"}  # RandomBatchedPolicy's policy_id
    if config.teacher:
        rows["teacher"] = config.teacher
    todo = []
    for label, policy in rows.items():
        path = config.results_dir / "reference" / f"{label}.json"
        if not path.is_file():
            if label == "teacher":
                PolicyRegistry(config.registry).load_net(policy)
            todo.append((label, policy))
            continue
        ref = read_reference(path)
        for field, old, new in (("policy_id", ref["policy_id"], policy), ("episodes", ref["episodes"], config.episodes)):
            if old != new:
                flag = "--teacher" if field == "policy_id" else "--episodes"
                raise ValueError(f"{path}: {field} is {old!r} there, {new!r} requested ({flag}); the reference rows are "
                                 f"played once per experiment and kept: run with its settings, or use another --results")
    return tuple(todo)


def _play_reference_rows(config: RunnerConfig, prepared: PreparedExperiment, on_event) -> None:
    """The random floor and the teacher on the same seeded episodes, once per experiment."""
    from workers.appo_policy import BatchedAppoPolicy
    from workers.episodes import RandomBatchedPolicy
    from workers.evaluation import evaluate
    from workers.policy_registry import PolicyRegistry

    for label, name in prepared.references:
        path = config.results_dir / "reference" / f"{label}.json"
        t0 = time.perf_counter()
        if label == "random":
            policy = RandomBatchedPolicy(0)
        else:
            net, _ = PolicyRegistry(config.registry).load_net(name)
            policy = BatchedAppoPolicy(net, config.envs, seed=0, policy_id=name)
        ev = evaluate(policy, config.episodes, seed=0, num_envs=config.envs).to_json()
        write_json(path, {**ev, "label": label, "dataset": prepared.data_facts, "wall_s": time.perf_counter() - t0})
        on_event(f"{label}: return {ev['return_mean']:.2f} ± {ev['return_std']:.2f}")
