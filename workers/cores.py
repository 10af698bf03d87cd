"""One core per process for the processes that step ViZDoom engines (rollout actors, evaluation
workers): :func:`claim_a_core` pins the calling process, and the engines it starts afterwards, to a
core that the fewest other such processes on this machine hold.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

CORE_CLAIMS = Path(tempfile.gettempdir()) / "corridor-core-claims"  # one machine's claims, whatever job or Ray node
MAX_CLAIMS_PER_CORE = 64
_HELD_CLAIMS: list = []  # this process's claim files: open (and locked) until it ends


def claim_a_core(directory: Path = CORE_CLAIMS) -> int | None:
    """Pin this process, and the ViZDoom engines it starts afterwards (they inherit it), to one of the
    cores it may use: the first that the fewest other claimers on this machine hold. -> that core, or
    None where there is nothing to choose (one core, no ``sched_setaffinity``, claims unwritable).

    A claim is an ``flock`` on ``cpu<N>.<depth>`` in ``directory``, held until the process ends, however
    it ends (a killed actor's replacement finds its core free), so actors of one rollout, of two jobs, or
    of two Ray nodes on one machine spread over its cores without knowing of each other. An actor and its
    engines on a core of their own took 8-22% more steps/s than free to move (2 actors x 16 envs, fast:
    1,563-1,776 -> 1,914-1,920; x 8, exact: 1,235-1,282 -> 1,331-1,483; cores busy 94-96% -> 99%; four
    alternating runs on one Sapphire Rapids machine): an actor waits for each engine's step, which then
    runs on its core, not wherever the other actor's policy pass leaves room.

    Not in a container whose CPU quota is below the cores it may run on (Kubernetes without a
    cpuset): those cores are shared with processes that see none of these claims."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    quota = cpu_quota()
    if len(cpus) < 2 or (quota is not None and quota < len(cpus)):
        return None
    try:
        directory.mkdir(exist_ok=True)
    except OSError:
        return None
    for depth in range(MAX_CLAIMS_PER_CORE):
        for cpu in cpus:
            try:
                claim = open(directory / f"cpu{cpu}.{depth}", "a")
            except OSError:  # another user's claim file: taken
                continue
            try:
                fcntl.flock(claim, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                claim.close()
                continue
            _HELD_CLAIMS.append(claim)
            os.sched_setaffinity(0, {cpu})
            return cpu
    return None


def cpu_quota(cgroup: Path = Path("/sys/fs/cgroup")) -> float | None:
    """This process's CFS CPU quota in cores (cgroup v2 ``cpu.max``, or v1 ``cpu/cpu.cfs_quota_us``), None if none."""
    try:
        quota, period = (cgroup / "cpu.max").read_text().split()[:2]
    except (OSError, ValueError):
        try:
            quota = (cgroup / "cpu" / "cpu.cfs_quota_us").read_text().strip()
            period = (cgroup / "cpu" / "cpu.cfs_period_us").read_text().strip()
        except OSError:
            return None
    try:
        return None if quota == "max" or int(quota) < 0 else int(quota) / int(period)
    except ValueError:
        return None
