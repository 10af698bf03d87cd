"""Every resource limit of the server, decided here: what one request, the job queue and the
inference sessions may take, the machine-based defaults of those settings, and the checks that
refuse a request over a limit (422 naming the limit and the setting that raises it) or a full
queue or session table (429 with ``Retry-After``).

The defaults come from the machine the server runs on (its cores and memory, within the CPU quota
and memory limit of its cgroup v2, a container's limits; cgroup v1 is not read), at the costs
measured on this project's rollouts (issue 19): one rollout worker process ~680 MB, one ViZDoom
engine ~25 MB. One request may take at most half of the memory, so ``max_rollout_workers x 680 MB
+ max_envs_per_request x 25 MB`` stays within it, and at most ``ENVS_PER_CORE`` engines per core
(past that an engine waits for its core).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from services.errors import Busy, Invalid

WORKER_MB = 680  # measured: one rollout worker (torch and the policy), with its first engine
ENGINE_MB = 25  # measured: each further ViZDoom engine of a worker
ENVS_PER_CORE = 16  # engines a core keeps busy (the policy's batched forward is the bottleneck)
REQUEST_MEMORY_SHARE = 0.5  # of the machine's memory, for one request
EVAL_ENVS_PER_WORKER = 8  # engines per evaluation process (the server's choice, not the request's)
RETRY_AFTER_S = 5  # what a 429 suggests
CGROUP_ROOT = Path("/sys/fs/cgroup")  # where cgroup v2 is mounted (a container's limits are there)


def usable_cpus() -> list[int]:
    """The CPUs this process may run on (its affinity, as under taskset or a container's cpuset)."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))


def _cgroup_files(root: Path, name: str) -> list[str]:
    """The contents of the cgroup v2 file ``name`` in this process's cgroup (``/proc/self/cgroup``'s
    ``0::`` line, under ``root``) and in each of its parents up to ``root``: a limit on a parent binds
    too. Folders without the file, and a machine without cgroup v2 there, give nothing."""
    try:
        own = next((line[3:] for line in Path("/proc/self/cgroup").read_text().splitlines() if line.startswith("0::")), "/")
    except OSError:  # not Linux
        own = "/"
    folder = root / own.strip("/")
    found = []
    for where in (folder, *folder.parents):
        try:
            found.append((where / name).read_text().strip())
        except OSError:
            pass
        if where == root:
            break
    return found


def cgroup_cpu_limit(root: Path = CGROUP_ROOT) -> int | None:
    """The cores a cgroup v2 CPU quota allows (``cpu.max``: "QUOTA PERIOD" in microseconds, rounded
    up: a quota of 1.5 cores keeps 2 busy), the tightest of this cgroup and its parents; None when
    none has a quota ("max") or there is no cgroup v2 at ``root``."""
    cores = []
    for text in _cgroup_files(root, "cpu.max"):
        quota, _, period = text.partition(" ")
        try:
            cores.append(max(1, math.ceil(int(quota) / int(period))))
        except (ValueError, ZeroDivisionError):  # "max": no quota here
            continue
    return min(cores, default=None)


def cgroup_memory_limit_mb(root: Path = CGROUP_ROOT) -> int | None:
    """The cgroup v2 memory limit (``memory.max``, bytes) in MB, the tightest of this cgroup and its
    parents; None when none has one ("max") or there is no cgroup v2 at ``root``."""
    limits = []
    for text in _cgroup_files(root, "memory.max"):
        try:
            limits.append(int(text) // 2**20)
        except ValueError:  # "max": no limit here
            continue
    return min(limits, default=None)


def machine_cores(root: Path = CGROUP_ROOT) -> int:
    """The cores this process may keep busy: its CPU affinity, within its cgroup's CPU quota (a
    container's CPU limit)."""
    cores, quota = len(usable_cpus()), cgroup_cpu_limit(root)
    return cores if quota is None else min(cores, quota)


def inference_slots(torch_threads: int | None) -> list[frozenset[int]]:
    """The cores of each forward pass the server may run at once (``services.batching``): as many
    passes as this process's cores hold at ``torch_threads`` threads each (None: one pass on all),
    each on cores of its own."""
    cores = usable_cpus()[:machine_cores()]  # no more passes at once than a CPU quota keeps busy
    per = min(torch_threads or len(cores), len(cores))
    return [frozenset(cores[k * per:(k + 1) * per]) for k in range(len(cores) // per)]


def machine_memory_mb(root: Path = CGROUP_ROOT) -> int:
    """This machine's physical memory, within its cgroup's memory limit (a container's)."""
    try:
        physical = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20)
    except (ValueError, OSError, AttributeError):  # not POSIX: assume a small machine
        physical = 4096
    limit = cgroup_memory_limit_mb(root)
    return physical if limit is None else min(physical, limit)


def _request_budget_mb() -> int:
    return int(machine_memory_mb() * REQUEST_MEMORY_SHARE)


def default_max_rollout_workers() -> int:
    """Rollout workers one request may ask for: one per core (at least 2), as memory allows."""
    return max(1, min(max(2, machine_cores()), _request_budget_mb() // (WORKER_MB + ENGINE_MB)))


def default_max_envs_per_request() -> int:
    """Engines one request may ask for in all (workers x envs_per_worker): ENVS_PER_CORE per core,
    as the memory left by the largest allowed number of workers allows."""
    left = _request_budget_mb() - default_max_rollout_workers() * WORKER_MB
    return max(1, min(ENVS_PER_CORE * machine_cores(), left // ENGINE_MB))


def check_rollout(settings, steps: int, workers: int, envs_per_worker: int) -> None:
    """A rollout request within the settings' bounds (422 naming the field, the limit and the setting)."""
    if steps > settings.max_rollout_steps:
        raise Invalid(f"steps {steps} is more than the limit of {settings.max_rollout_steps} "
                      f"(settings: max_rollout_steps)", field="steps")
    if workers > settings.max_rollout_workers:
        raise Invalid(f"workers {workers} is more than the limit of {settings.max_rollout_workers} "
                      f"(settings: max_rollout_workers)", field="workers")
    engines = max(workers, 1) * envs_per_worker  # workers 0: one worker in the job's process
    if engines > settings.max_envs_per_request:
        raise Invalid(f"{max(workers, 1)} worker(s) x {envs_per_worker} envs_per_worker = {engines} environments, more than "
                      f"the limit of {settings.max_envs_per_request} per request (settings: max_envs_per_request)",
                      field="envs_per_worker")


def check_episodes(settings, episodes: int) -> None:
    """An evaluation's (or a schedule's) episodes within max_eval_episodes."""
    if episodes > settings.max_eval_episodes:
        raise Invalid(f"episodes {episodes} is more than the limit of {settings.max_eval_episodes} "
                      f"(settings: max_eval_episodes)", field="episodes")


def check_schedules(settings, existing: int) -> None:
    if existing >= settings.max_schedules:
        raise Invalid(f"{existing} schedules exist, the limit is {settings.max_schedules} (settings: max_schedules); "
                      f"delete one first")


def admit_job(settings, active: int) -> None:
    """Room in the job queue for one more job (429 with Retry-After beyond it)."""
    if active >= settings.max_running_jobs + settings.max_queued_jobs:
        raise Busy(f"the job queue is full: {settings.max_running_jobs} running and {settings.max_queued_jobs} waiting "
                   f"(settings: max_running_jobs, max_queued_jobs); try again later", retry_after=RETRY_AFTER_S)


def admit_session(max_sessions: int, max_per_token: int, open_total: int, open_of_token: int) -> None:
    """Room for one more session of this token, and in all (429 with Retry-After)."""
    if open_of_token >= max_per_token:
        raise Busy(f"this token has {open_of_token} sessions open, the limit per token is {max_per_token} "
                   f"(settings: max_sessions_per_token); end one first", retry_after=RETRY_AFTER_S)
    if open_total >= max_sessions:
        raise Busy(f"{open_total} sessions are open, the limit is {max_sessions} (settings: max_sessions); "
                   f"try again later", retry_after=RETRY_AFTER_S)
