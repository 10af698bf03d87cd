"""Building any playable policy from a plain description, in this process or a worker process.

``PolicySource`` is picklable, so parallel evaluation sends it to worker processes, which build
the policy there: the random floor, an exported APPO policy, or a trained Decision Transformer.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class PolicySource:
    kind: str  # random | appo | dt
    name: str  # 'random', an exported policy name, or a training run directory
    seed: int = 0
    greedy: bool = False
    target_rtg: float | None = None  # dt only
    registry: str | None = None  # appo only

    def __call__(self, num_envs: int, worker: int = 0):
        from workers.appo_policy import ActionMixing, BatchedAppoPolicy
        from workers.episodes import RandomBatchedPolicy
        from workers.policies import PolicyRegistry

        seed = self.seed * 1000 + worker
        if self.kind == "random":
            return RandomBatchedPolicy(seed)
        if self.kind == "appo":
            net, _ = PolicyRegistry(Path(self.registry) if self.registry else None).load_net(self.name)
            return BatchedAppoPolicy(net, num_envs, ActionMixing(greedy=self.greedy), seed=seed, policy_id=self.name)
        from training.policy import DecisionTransformerSource

        return DecisionTransformerSource(self.name, self.target_rtg, self.seed, self.greedy)(num_envs, worker)


def resolve(model: str, *, seed: int, greedy: bool, target_rtg: str, registry: Path | None) -> tuple[PolicySource, dict]:
    """'random', a training run directory, or an exported policy name -> (source, facts for the result)."""
    if model == "random":
        return PolicySource("random", "random", seed), {}
    run_dir = Path(model)
    if run_dir.name == "model.pt" and run_dir.is_file():  # the checkpoint itself, as a user may pass it
        run_dir = run_dir.parent
    if (run_dir / "model.pt").is_file():
        from training.train import load_model

        _, cfg = load_model(run_dir / "model.pt")
        extra = {"variant": cfg.model.variant, "pe": cfg.model.pe}
        if target_rtg == "auto":
            data = json.loads((run_dir / "data.json").read_text())
            target = float(data["return"]["max"])
            extra["target_rtg_source"] = f"max episode return of the training data {data.get('dataset') or Path(data.get('path', '?')).name}"
        else:
            target = float(target_rtg)
        extra["target_rtg"] = target
        return PolicySource("dt", str(run_dir), seed, greedy, target), extra
    from workers.policies import PolicyRegistry

    PolicyRegistry(registry).card(model)  # KeyError naming the known policies
    return PolicySource("appo", model, seed, greedy, registry=str(registry) if registry else None), {}
