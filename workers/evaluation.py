"""Evaluation: play N whole episodes with any batched policy and report their returns.

It takes a policy object (``act``/``reset``), never model code, so APPO experts, Decision
Transformers and the random floor are evaluated by the same function.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from typing import Callable

import numpy as np

from workers.cores import claim_a_core
from workers.episodes import BatchedEpisodes, BatchedPolicy, episode_seed


@dataclasses.dataclass
class EvalResult:
    policy_id: str
    episodes: int
    seed: int
    returns: list[float]
    lengths: list[int]
    outcomes: list[str]
    seeds: list[int]
    recordings: list = dataclasses.field(default_factory=list)  # EpisodeBuffer of the first ``record`` episodes, in order

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def vest_rate(self) -> float:
        return float(np.mean([o == "vest" for o in self.outcomes]))

    def to_json(self) -> dict:
        return {
            "policy_id": self.policy_id,
            "episodes": self.episodes,
            "seed": self.seed,
            "return_mean": self.mean,
            "return_std": self.std,
            "vest_rate": self.vest_rate,
            "length_mean": float(np.mean(self.lengths)),
            "returns": self.returns,
            "lengths": self.lengths,
            "outcomes": self.outcomes,
            "seeds": self.seeds,
        }


EVAL_SEED_STREAM = 1_000_003  # evaluation episodes never reuse data-generation seeds (streams 0..W)


def _play(policy: BatchedPolicy, indices: list[int], seed: int, num_envs: int, record: int = 0) -> list:
    """Play the episodes with these indices (episode k always has the same engine seed); the steps
    of those with index below ``record`` are kept."""
    runner = BatchedEpisodes(
        min(num_envs, len(indices)), policy, lambda j: episode_seed(seed, EVAL_SEED_STREAM, indices[j]),
        record=(lambda j: indices[j] < record) if record else False, max_episodes=len(indices),
    )
    return [(indices[e.index], e.episode_return, e.length, e.outcome, e.seed, e.buffer) for e in runner.run_to_end()]


def _result(policy_id: str, episodes: int, seed: int, rows: list) -> EvalResult:
    rows = sorted(rows, key=lambda r: r[0])
    return EvalResult(policy_id=policy_id, episodes=episodes, seed=seed, returns=[r[1] for r in rows],
                      lengths=[r[2] for r in rows], outcomes=[r[3] for r in rows], seeds=[r[4] for r in rows],
                      recordings=[r[5] for r in rows if r[5] is not None])


def evaluate(policy: BatchedPolicy, episodes: int, seed: int = 0, num_envs: int = 8, record: int = 0) -> EvalResult:
    """``record``: keep the frames, actions and rewards of the first ``record`` episodes (``recordings``)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not 0 <= record <= episodes:
        raise ValueError(f"record must be between 0 and the {episodes} episodes, got {record}")
    return _result(policy.policy_id, episodes, seed, _play(policy, list(range(episodes)), seed, num_envs, record))


def _play_slice(make_policy: Callable[[int, int], BatchedPolicy], worker: int, indices: list[int], seed: int, num_envs: int,
                record: int = 0):
    import torch

    torch.set_num_threads(1)
    policy = make_policy(min(num_envs, len(indices)), worker)
    return policy.policy_id, _play(policy, indices, seed, num_envs, record)


def evaluate_parallel(
    make_policy: Callable[[int, int], BatchedPolicy], episodes: int, seed: int = 0, workers: int = 1, num_envs: int = 8,
    record: int = 0,
) -> EvalResult:
    """Episodes split over ``workers`` processes; ``make_policy(num_envs, worker)`` must be picklable.

    Episode k has the same engine seed however many workers play, so results stay comparable;
    a sampling policy's own random draws differ with the split."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not 0 <= record <= episodes:
        raise ValueError(f"record must be between 0 and the {episodes} episodes, got {record}")
    workers = max(1, min(workers, episodes))
    if workers == 1:
        return evaluate(make_policy(num_envs, 0), episodes, seed, num_envs, record)
    slices = [list(range(w, episodes, workers)) for w in range(workers)]
    # each process of the pool, once, before its engines start: it and they on a core of their own (80 expert
    # episodes on 2 workers: 5.74 and 5.16 s against 6.37 and 5.81 free to move; a DT's 24: 3-5% less)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=claim_a_core) as pool:
        parts = list(pool.map(_play_slice, [make_policy] * workers, range(workers), slices, [seed] * workers, [num_envs] * workers,
                              [record] * workers))
    return _result(parts[0][0], episodes, seed, [row for _, rows in parts for row in rows])
