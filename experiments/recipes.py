"""The recipes in ``regimes.toml``: data regimes (a rollout each) and experiments (runs over a regime).

Read once and validated here; an unknown regime, experiment, variant or PE mode is refused with
the valid names before any work starts.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

RECIPES = Path(__file__).with_name("regimes.toml")


@dataclasses.dataclass(frozen=True)
class Regime:
    name: str
    policy: str
    steps: int
    workers: int
    envs_per_worker: int
    seed: int
    episode_epsilons: tuple[float, ...] = ()
    about: str = ""

    def recipe(self) -> dict:
        """What the dataset's manifest records, and what regenerates the dataset."""
        return {"regime": self.name, "policy": self.policy, "steps": self.steps, "workers": self.workers,
                "envs_per_worker": self.envs_per_worker, "seed": self.seed, "episode_epsilons": list(self.episode_epsilons)}


@dataclasses.dataclass(frozen=True)
class ExperimentPlan:
    name: str
    regime: str
    combos: tuple[tuple[str, str], ...]
    seeds: int = 3
    extra_targets: tuple[float, ...] = ()
    conditioning_targets: tuple[float, ...] = ()
    overrides: tuple[tuple[str, object], ...] = ()
    about: str = ""


def _load(path: Path = RECIPES) -> dict:
    """The recipe file; ValueError naming it when it is missing or not TOML."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such recipe file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not a valid recipe file ({exc})") from None


def regimes(path: Path = RECIPES) -> dict[str, Regime]:
    return {name: Regime(name=name, **{**body, "episode_epsilons": tuple(body.get("episode_epsilons", ()))})
            for name, body in _load(path).get("regimes", {}).items()}


def regime(name: str, path: Path = RECIPES) -> Regime:
    known = regimes(path)
    if name not in known:
        raise KeyError(f"unknown regime {name!r}; regimes are {', '.join(known)} ({path.name})")
    return known[name]


def experiments(path: Path = RECIPES) -> dict[str, ExperimentPlan]:
    from training.config import ModelConfig

    out = {}
    for name, body in _load(path).get("experiments", {}).items():
        combos = []
        for combo in body["combos"]:
            variant, _, pe = combo.partition("/")
            ModelConfig(variant=variant, pe=pe)  # unknown names fail here, naming the choices
            combos.append((variant, pe))
        out[name] = ExperimentPlan(
            name=name, regime=body["regime"], combos=tuple(combos), seeds=int(body.get("seeds", 3)),
            extra_targets=tuple(float(t) for t in body.get("extra_targets", ())),
            conditioning_targets=tuple(float(t) for t in body.get("conditioning_targets", ())),
            overrides=tuple(sorted(body.get("overrides", {}).items())), about=body.get("about", ""))
    return out


def experiment(name: str, path: Path = RECIPES) -> ExperimentPlan:
    known = experiments(path)
    if name not in known:
        raise KeyError(f"unknown experiment {name!r}; experiments are {', '.join(known)} ({path.name})")
    plan = known[name]
    regime(plan.regime, path)
    return plan
