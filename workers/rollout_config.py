"""A rollout job's settings, validated where they are made (CLI flags, a REST request, a regime's
recipe) and before anything heavy is imported: no torch, no Ray, no ViZDoom here."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from datasets.schema import CODECS, DEFAULT_CODEC, MAX_SEED
from workers.policy_knobs import ActionMixing, check_inference_mode

SLOTS_PER_STREAM = 1000  # the shard files one worker incarnation may write: slot = stream * SLOTS_PER_STREAM + seq
STREAMS_PER_INCARNATION = 1000  # seed streams of one incarnation, one per worker: stream = incarnation * this + worker index


def quotas(steps: int, workers: int) -> list[int]:
    """Each worker's quota of steps: ``ceil(steps / workers)``."""
    per = math.ceil(steps / workers)
    return [per] * workers


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    out: Path
    """dataset directory to create (must not hold a dataset yet)"""
    steps: int
    """stop once at least this many steps of whole episodes are committed"""
    policy: str = "random"
    """'random' or the name of an exported policy in the registry"""
    workers: int = 2
    """rollout workers (Ray actors); 0 runs one worker in this process without Ray"""
    envs_per_worker: int = 4
    """environments each worker steps together (one batched policy call per step)"""
    seed: int = 0
    """job seed: fixes every episode's engine seed and the policy's sampling"""
    codec: str = DEFAULT_CODEC
    """observation compression: zstd, lz4, gzip or none"""
    shard_steps: int = 20_000
    """a worker closes its shard and opens the next after this many steps"""
    mixing: ActionMixing = ActionMixing()
    """sub-optimal mixing knobs (greedy, temperature, epsilon-random sub-actions)"""
    address: str | None = None
    """Ray cluster address to join; None starts an embedded local Ray"""
    chunk_steps: int = 64
    """batched env steps per worker call (how often the coordinator hears from a worker)"""
    recipe: dict | None = None
    """recorded in the manifest (``extra.recipe``): what regenerates this dataset"""
    inference: str = "exact"
    """how the expert is computed: exact (fp32, the numerics every recorded dataset and recipe was made
    with) or fast (bf16 where the CPU runs it natively, Gumbel-max sampling: other actions, so recorded)"""
    continues: bool = False
    """the dataset at ``out`` exists (an interrupted rollout's): keep every committed shard and add
    whole episodes until ``steps`` are committed in all, with new seed streams and shard slots"""

    @classmethod
    def from_knobs(cls, *, out: str | Path, greedy: bool = False, temperature: float = 1.0, epsilon: float = 0.0,
                   episode_epsilons=(), **fields) -> "RolloutConfig":
        """The config from flat values, as the edges hold them (CLI flags, a REST rollout request, a
        regime's recipe): the mixing knobs become its ``ActionMixing``, the rest are its fields."""
        mixing = ActionMixing(greedy=greedy, temperature=temperature, epsilon=epsilon, episode_epsilons=tuple(episode_epsilons))
        return cls(out=Path(out), mixing=mixing, **fields)

    def __post_init__(self) -> None:
        for name in ("steps", "envs_per_worker", "shard_steps", "chunk_steps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if not 0 <= self.workers <= STREAMS_PER_INCARNATION:  # more: a replacement's stream would be another worker's
            raise ValueError(f"workers must be in [0, {STREAMS_PER_INCARNATION}], got {self.workers}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be in [0, {MAX_SEED}], got {self.seed}")
        # every shard a worker closes but its last holds >= shard_steps steps, so its quota needs at most
        # ceil(quota / shard_steps) shard files, and an incarnation has SLOTS_PER_STREAM of them
        quota = quotas(self.steps, max(self.workers, 1))[0]
        if math.ceil(quota / self.shard_steps) > SLOTS_PER_STREAM:
            raise ValueError(f"shard-steps {self.shard_steps} is too small for {self.steps} steps on {max(self.workers, 1)} "
                             f"worker(s): a worker writes at most {SLOTS_PER_STREAM} shards; give shard-steps >= "
                             f"{math.ceil(quota / SLOTS_PER_STREAM)}")
        if self.policy == "random" and self.mixing != ActionMixing():  # it would ignore them, and the manifest record them
            given = ", ".join(f"{f.name.replace('_', '-')}={getattr(self.mixing, f.name)}" for f in dataclasses.fields(ActionMixing)
                              if getattr(self.mixing, f.name) != f.default)
            raise ValueError(f"policy 'random' plays uniform random actions and takes no mixing knobs (greedy, temperature, "
                             f"epsilon, episode-epsilons); got {given}: choose an exported policy, or leave them out")
        if self.codec not in CODECS:
            raise ValueError(f"unknown codec {self.codec!r}; choose one of {', '.join(CODECS)}")
        check_inference_mode(self.inference, "inference")
