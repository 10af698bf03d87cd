"""Evaluation: play N whole episodes with any batched policy and report their returns.

It takes a policy object (``act``/``reset``), never model code, so APPO experts, Decision
Transformers and the random floor are evaluated by the same function.
"""

from __future__ import annotations

import dataclasses

import numpy as np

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


def evaluate(policy: BatchedPolicy, episodes: int, seed: int = 0, num_envs: int = 8) -> EvalResult:
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    runner = BatchedEpisodes(
        min(num_envs, episodes), policy, lambda k: episode_seed(seed, EVAL_SEED_STREAM, k), record=False, max_episodes=episodes
    )
    done = []
    try:
        while not runner.done:
            done.extend(runner.step())
    finally:
        runner.close()
    done.sort(key=lambda e: e.index)
    return EvalResult(
        policy_id=policy.policy_id,
        episodes=episodes,
        seed=seed,
        returns=[e.episode_return for e in done],
        lengths=[e.length for e in done],
        outcomes=[e.outcome for e in done],
        seeds=[e.seed for e in done],
    )
