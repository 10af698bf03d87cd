"""What a rollout or evaluation request says about its policy, without loading one: the mixing
knobs that make varied offline data, and the inference modes. Kept apart from
``workers.appo_policy`` (which imports torch) so that the CLI, the REST schemas and a rollout's
config validate a request in a fraction of a second."""

from __future__ import annotations

import dataclasses

MAX_TEMPERATURE = 100.0
"""the largest sampling temperature a request may ask, from the CLI as from REST (``RolloutRequest.temperature``)"""

INFERENCE_MODES = ("exact", "fast")
"""how the expert is computed: ``exact`` (fp32, the numerics every recorded dataset and recipe was
made with) or ``fast`` (bf16 where the CPU runs it natively; see ``workers.appo_policy``)"""


def check_inference_mode(mode: str, what: str = "inference mode") -> str:
    """``mode`` if it is one of :data:`INFERENCE_MODES`; else a ValueError naming ``what`` and the choices."""
    if mode not in INFERENCE_MODES:
        raise ValueError(f"unknown {what} {mode!r}; choose one of {', '.join(INFERENCE_MODES)}")
    return mode


@dataclasses.dataclass(frozen=True)
class ActionMixing:
    """Sub-optimal mixing knobs for varied offline data; recorded in dataset manifests."""

    greedy: bool = False
    """argmax of each sub-action instead of sampling"""
    temperature: float = 1.0
    """logits are divided by this before sampling"""
    epsilon: float = 0.0
    """probability that each sub-action is replaced by a uniform random one"""
    episode_epsilons: tuple[float, ...] = ()
    """if given, each episode draws its epsilon uniformly from these (1.0 = a uniform random episode)"""

    def __post_init__(self) -> None:
        object.__setattr__(self, "episode_epsilons", tuple(float(e) for e in self.episode_epsilons))
        for e in self.episode_epsilons:
            if not 0.0 <= e <= 1.0:
                raise ValueError(f"episode epsilons must be in [0, 1], got {e}")
        if self.episode_epsilons and self.epsilon:
            raise ValueError("give epsilon or episode epsilons, not both")
        if not 0 < self.temperature <= MAX_TEMPERATURE:  # NaN too: it fails every comparison
            raise ValueError(f"temperature must be in (0, {MAX_TEMPERATURE:g}], got {self.temperature}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")
