"""The recipes in ``regimes.toml``: data regimes (a rollout each) and experiments (runs over a regime).

Read and validated here, the whole file at once, before any work starts: every table's keys and
their types, each experiment's regime, combinations (known variants and PE modes, none twice) and
seed count, and its overrides through the training config's own validation (at the ``cpu``
preset, the study's). A bad file is refused with a ValueError like ``FILE [experiments.small]
combos: ...; valid: ...``; an unknown regime or experiment asked for by name is a KeyError naming
the valid ones.
"""

from __future__ import annotations

import dataclasses
import math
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


# each table's keys: (type, required); "numbers" is a list of finite numbers
_REGIME_KEYS = {"policy": (str, True), "steps": (int, True), "workers": (int, True), "envs_per_worker": (int, True),
                "seed": (int, True), "episode_epsilons": ("numbers", False), "about": (str, False)}
_EXPERIMENT_KEYS = {"regime": (str, True), "combos": (list, True), "seeds": (int, False), "extra_targets": ("numbers", False),
                    "conditioning_targets": ("numbers", False), "overrides": (dict, False), "about": (str, False)}
_SET_BY_THE_PLAN = ("variant", "pe", "seed", "model")  # an override of these would fight the combos and seeds


class _Table:
    """One table of the file, for messages ``FILE [experiments.small] key: what; valid: ...``."""

    def __init__(self, path: Path, kind: str, name: str, body, keys: dict):
        self.where = f"{path} [{kind}.{name}]"
        if not isinstance(body, dict):
            raise ValueError(f"{self.where}: must be a table of {', '.join(keys)}, got {body!r}")
        for key in body:
            if key not in keys:
                self.fail(key, "unknown key", ", ".join(keys))
        for key, (kind_of, required) in keys.items():
            if key not in body:
                if required:
                    self.fail(key, "missing")
                continue
            value = body[key]
            if kind_of == "numbers":
                ok = isinstance(value, list) and all(_is_number(v) for v in value)
                what = "a list of finite numbers"
            elif kind_of is int:
                ok, what = isinstance(value, int) and not isinstance(value, bool), "an integer"
            else:
                ok, what = isinstance(value, kind_of), {str: "a string", list: "a list", dict: "a table"}[kind_of]
            if not ok:
                self.fail(key, f"must be {what}, got {value!r}")
        self.body = body

    def fail(self, key: str, what: str, valid: str | None = None):
        raise ValueError(f"{self.where} {key}: {what}" + (f"; valid: {valid}" if valid else ""))

    def at_least(self, key: str, low: int) -> None:
        if key in self.body and self.body[key] < low:
            self.fail(key, f"must be >= {low}, got {self.body[key]}")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _load(path: Path = RECIPES) -> dict:
    """The recipe file; ValueError naming it when it is missing or not TOML."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such recipe file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not a valid recipe file ({exc})") from None


def _regime(path: Path, name: str, body) -> Regime:
    t = _Table(path, "regimes", name, body, _REGIME_KEYS)
    t.at_least("steps", 1)
    t.at_least("workers", 0)
    t.at_least("envs_per_worker", 1)
    if not all(0 <= e <= 1 for e in body.get("episode_epsilons", ())):
        t.fail("episode_epsilons", f"each must be in [0, 1], got {body['episode_epsilons']}")
    return Regime(name=name, **{**body, "episode_epsilons": tuple(float(e) for e in body.get("episode_epsilons", ()))})


def _experiment(path: Path, name: str, body, regimes: dict[str, Regime]) -> ExperimentPlan:
    from training.config import PE_MODES, TOKENIZERS, ModelConfig, preset_config

    t = _Table(path, "experiments", name, body, _EXPERIMENT_KEYS)
    if body["regime"] not in regimes:
        t.fail("regime", f"unknown regime {body['regime']!r}", ", ".join(regimes))
    valid = f"VARIANT/PE with VARIANT one of {', '.join(TOKENIZERS)} and PE one of {', '.join(PE_MODES)}"
    if not body["combos"]:
        t.fail("combos", "empty", valid)
    combos = []
    for combo in body["combos"]:
        if not isinstance(combo, str) or combo.count("/") != 1:
            t.fail("combos", f"{combo!r} is not a VARIANT/PE string", valid)
        variant, pe = combo.split("/")
        try:
            ModelConfig(variant=variant, pe=pe)
        except ValueError as exc:
            t.fail("combos", f"{combo!r}: {exc}")
        if (variant, pe) in combos:
            t.fail("combos", f"{combo!r} is listed twice")
        combos.append((variant, pe))
    t.at_least("seeds", 1)
    for key in ("extra_targets", "conditioning_targets"):
        labels = [f"{float(x):g}" for x in body.get(key, ())]
        if len(set(labels)) != len(labels):
            t.fail(key, f"a target is listed twice: {body[key]}")
    overrides = body.get("overrides", {})
    for key in overrides:
        if key in _SET_BY_THE_PLAN:
            t.fail("overrides", f"{key!r} is set by the experiment's combos and seeds, not an override")
    for variant, pe in combos:
        try:
            preset_config("cpu", variant=variant, pe=pe, **overrides)
        except (ValueError, TypeError) as exc:
            t.fail("overrides", f"{exc} ({variant}/{pe})")
    return ExperimentPlan(
        name=name, regime=body["regime"], combos=tuple(combos), seeds=body.get("seeds", 3),
        extra_targets=tuple(float(x) for x in body.get("extra_targets", ())),
        conditioning_targets=tuple(float(x) for x in body.get("conditioning_targets", ())),
        overrides=tuple(sorted(overrides.items())), about=body.get("about", ""))


def load_recipes(path: Path = RECIPES) -> tuple[dict[str, Regime], dict[str, ExperimentPlan]]:
    """Every regime and experiment of the file, the whole file validated; ValueError naming the table and key."""
    path = Path(path)
    raw = _load(path)
    for key in raw:
        if key not in ("regimes", "experiments"):
            raise ValueError(f"{path} [{key}]: unknown table; valid: regimes, experiments")
    for key in ("regimes", "experiments"):
        if not isinstance(raw.get(key, {}), dict):
            raise ValueError(f"{path} {key}: must be tables [{key}.NAME], got {raw[key]!r}")
    regimes = {name: _regime(path, name, body) for name, body in raw.get("regimes", {}).items()}
    plans = {name: _experiment(path, name, body, regimes) for name, body in raw.get("experiments", {}).items()}
    return regimes, plans


def regimes(path: Path = RECIPES) -> dict[str, Regime]:
    return load_recipes(path)[0]


def regime(name: str, path: Path = RECIPES) -> Regime:
    known = regimes(path)
    if name not in known:
        raise KeyError(f"unknown regime {name!r}; regimes are {', '.join(known)} ({Path(path).name})")
    return known[name]


def experiments(path: Path = RECIPES) -> dict[str, ExperimentPlan]:
    return load_recipes(path)[1]


def experiment(name: str, path: Path = RECIPES) -> ExperimentPlan:
    known = experiments(path)
    if name not in known:
        raise KeyError(f"unknown experiment {name!r}; experiments are {', '.join(known)} ({Path(path).name})")
    return known[name]
