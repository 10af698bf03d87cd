"""How a model becomes something that plays: the one policy factory of corridor.

A model is ``random`` (the floor), an exported APPO policy (by name, in the policy registry) or a
trained Decision Transformer (a run directory holding ``model.pt`` and ``data.json``; in the
server, ``models/<name>``). :class:`PolicySource` is the picklable description of one, which
parallel evaluation sends to worker processes and which builds the batched player there; the
``*_source`` functions make it and the facts recorded with a result. The CLI (:func:`resolve`),
the server's catalog, evaluation jobs, sessions and ``/v1/act`` all come here; the "auto" target
return-to-go is decided by ``training.dt_player.resolve_target_rtg``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from services.errors import Invalid

DT, APPO, RANDOM = "decision-transformer", "appo", "random"  # the one name of each kind: sources, catalog, results
KINDS = (RANDOM, APPO, DT)


@dataclasses.dataclass(frozen=True)
class PolicySource:
    kind: str  # random | appo | decision-transformer
    name: str  # 'random', an exported policy name, or a training run directory
    seed: int = 0
    greedy: bool = False
    target_rtg: float | None = None  # dt only
    registry: str | None = None  # appo only

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown policy kind {self.kind!r}; choose one of {', '.join(KINDS)}")

    def __call__(self, num_envs: int, worker: int = 0):
        """The batched player for ``num_envs`` environments (worker ``worker`` of an evaluation)."""
        # lazy: the CLI and the server start without torch
        if self.kind == DT:
            from training.dt_player import DecisionTransformerSource

            return DecisionTransformerSource(self.name, self.target_rtg, self.seed, self.greedy)(num_envs, worker)
        from workers.appo_policy import make_batched_policy
        from workers.policy_knobs import ActionMixing

        net = None if self.kind == RANDOM else _registry(self.registry).load_net_cached(self.name)
        return make_batched_policy(net, num_envs, ActionMixing(greedy=self.greedy), seed=self.seed * 1000 + worker,
                                   policy_id=self.name)


def _registry(root: str | Path | None):
    from workers.policy_registry import PolicyRegistry

    return PolicyRegistry(Path(root) if root else None)


def refuse_unconditioned_target(name: str, kind: str, target_rtg: float | str | None) -> None:
    """A number for the target return would be ignored by any model but a Decision Transformer (the
    only one conditioned on it): refused, for the CLI and the server alike."""
    if kind != DT and target_rtg not in ("auto", None):
        what = "the uniform-random policy" if kind == RANDOM else "an exported APPO policy"
        raise Invalid(f"target_rtg applies to Decision Transformers only, and {name!r} is {what} (leave target_rtg out, or 'auto')",
                      field="target_rtg")


def random_source(seed: int = 0, greedy: bool = False) -> tuple[PolicySource, dict]:
    return PolicySource(RANDOM, RANDOM, seed, greedy), {"model": RANDOM, "kind": RANDOM}


def appo_source(name: str, registry: str | Path | None, seed: int = 0, greedy: bool = False) -> tuple[PolicySource, dict]:
    """An exported APPO policy; KeyError naming the exported policies if there is none by that name."""
    reg = _registry(registry)
    reg.card(name)
    return PolicySource(APPO, name, seed, greedy, registry=str(reg.root)), {"model": name, "kind": APPO}


def dt_source(run_dir: Path, data: dict, *, name: str, variant: str, pe: str, seed: int = 0, greedy: bool = False,
              target_rtg: float | str | None = "auto") -> tuple[PolicySource, dict]:
    """A trained Decision Transformer; ``data`` is its training data's summary (``data.json`` or a
    model card's ``data``: its ``return.max`` is the "auto" target)."""
    from training.dt_player import resolve_target_rtg

    target, origin = resolve_target_rtg(target_rtg, float(data["return"]["max"]))
    facts = {"model": name, "kind": DT, "variant": variant, "pe": pe, "target_rtg": target,
             "target_rtg_source": origin}
    return PolicySource(DT, str(run_dir), seed, greedy, target), facts


def run_directory(path: Path) -> Path:
    """A training run's directory, given as itself or as its model.pt (as a user may pass it)."""
    path = Path(path)
    return path.parent if path.name == "model.pt" and path.is_file() else path


RUN_DATA_KEYS = ("episodes", "steps", "return")  # what data.json says of the training data that a model's card keeps


def read_run(run_dir: Path) -> tuple[dict, object]:
    """A training run's data.json and config; ValueError naming the file if it is not one."""
    from training.train import load_model_cached

    _, cfg = load_model_cached(Path(run_dir) / "model.pt")
    path = Path(run_dir) / "data.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{run_dir}: no data.json beside model.pt: not a run directory written by `corridor train`") from None
    except ValueError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); not a data.json written by `corridor train`") from None
    except OSError as exc:
        raise ValueError(f"{path}: unreadable ({exc.strerror or exc})") from None
    missing = [k for k in RUN_DATA_KEYS if not isinstance(data, dict) or k not in data]
    if not missing and not (isinstance(data["return"], dict) and "max" in data["return"]):
        missing = ["return.max"]  # the "auto" target
    if missing:
        raise ValueError(f"{path} lacks {', '.join(missing)}: not a data.json written by `corridor train`")
    return data, cfg


def resolve(model: str, *, seed: int, greedy: bool, target_rtg: float | str | None, registry: Path | None) -> tuple[PolicySource, dict]:
    """For the CLI: 'random', a training run directory (or its model.pt), or an exported policy name."""
    if model == RANDOM:
        refuse_unconditioned_target(model, RANDOM, target_rtg)
        return random_source(seed, greedy)
    run_dir = run_directory(Path(model))
    if (run_dir / "model.pt").is_file():
        data, cfg = read_run(run_dir)
        return dt_source(run_dir, data, name=run_dir.name, variant=cfg.model.variant, pe=cfg.model.pe, seed=seed,
                         greedy=greedy, target_rtg=target_rtg)
    not_a_run = f"{model}: " + ("not a training run directory (no model.pt)" if run_dir.exists() else "no such directory")
    if "/" in model:  # a path, never a policy name: what is wrong with it as a run
        raise ValueError(not_a_run)
    try:
        source = appo_source(model, registry, seed, greedy)  # KeyError naming the policies, before a target is judged
    except KeyError:
        if run_dir.exists():  # no such policy, but a directory of that name here: meant as a run
            raise ValueError(not_a_run) from None
        raise
    refuse_unconditioned_target(model, APPO, target_rtg)
    return source
