"""Configuration of Decision Transformer training: the model, the run, and the presets.

Values are validated here, once; an unknown variant or position-encoding mode is refused with
the valid names. The tokeniser registry (:data:`TOKENIZERS`) is the one list of variants: the CLI,
REST and the reports read it, and adding a tokeniser is one file in ``training/models/`` and one
line there (the class is named by its import path, so this module needs no torch). ``warmup`` counts optimizer steps (the thesis gives "warmup = 2000" without a
unit; the original DT code counted tokens, which at batch 128 x 60 would be a fraction of one
step): ``warmup_unit`` switches to the original's token counting.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from datasets.sampler import SAMPLER_MODES
from datasets.schema import ACTION_NVEC, MAX_SEED

BF16_MODES = ("auto", "on", "off")
WARMUP_UNITS = ("steps", "tokens")  # what warmup counts: optimizer steps, or action labels (the original DT code)
DEVICES = ("auto", "cpu", "cuda")
MAX_BATCH_STEPS = 65_536
"""a training batch holds at most this many steps (batch_size x context_len): 1.8 GB of uint8 frames"""


class Tokenizer(NamedTuple):
    cls: str
    """'module:Class' of the action tokeniser, imported only when a model is built"""
    tokens: int | None
    """action tokens per step; None: one per action group (the variant takes ``groups``)"""
    about: str


TOKENIZERS: dict[str, Tokenizer] = {
    "baseline": Tokenizer("training.models.baseline:BaselineActionTokenizer", 1, "one token per action"),
    "mat": Tokenizer("training.models.mat:MatActionTokenizer", 4, "one token per sub-action"),
    "msat": Tokenizer("training.models.msat:MsatActionTokenizer", 4, "one token per sub-action, with the state"),
    "grouped": Tokenizer("training.models.grouped:GroupedActionTokenizer", None, "one token per group of sub-actions, with the state"),
}
VARIANTS = tuple(TOKENIZERS)

SUB_ACTIONS = ("turn", "move", "strafe", "attack")  # the dimensions of the Tuple(3, 3, 3, 2) action, in order
AUTO_GROUPS = "auto"  # groups read from the training data's action structure (training.action_structure)
AUTO_TARGET = "auto"  # a target return-to-go that means "the best episode return of the training data"


def given_target_rtg(target_rtg: float | str | None) -> float | None:
    """A target return-to-go as given: None for ``"auto"`` (or None), else the finite number it is;
    ValueError naming the forms it may take. Light (no torch), so the CLI checks a flag with it too."""
    if target_rtg is None or target_rtg == AUTO_TARGET:
        return None
    if isinstance(target_rtg, bool):
        raise ValueError(f"target return-to-go must be a number or {AUTO_TARGET!r}, got {target_rtg!r}")
    try:
        value = float(target_rtg)
    except (TypeError, ValueError):
        raise ValueError(f"target return-to-go must be a number or {AUTO_TARGET!r}, got {target_rtg!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"target return-to-go must be finite, got {target_rtg!r}")
    return value
PE_MODES = ("standard", "none", "action-fourier")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    variant: str = "baseline"
    """action tokeniser: baseline (1 token per action), mat (1 per sub-action), msat (sub-action + state), grouped (1 per group + state)"""
    pe: str = "standard"
    """position encoding: standard (DT's global timestep + learned position), none, action-fourier"""
    n_layer: int = 8
    """transformer blocks"""
    n_head: int = 8
    """attention heads per block"""
    d_model: int = 128
    """token width"""
    context_len: int = 60
    """K: steps per context window"""
    max_timestep: int = 1024
    """size of the global timestep embedding (episodes last at most 525 steps)"""
    embd_pdrop: float = 0.1
    resid_pdrop: float = 0.1
    attn_pdrop: float = 0.3
    groups: tuple[tuple[str, ...], ...] | str | None = None
    """variant grouped only: a partition of turn, move, strafe, attack, e.g. 'turn+attack,move+strafe'
    (or a list of lists), or 'auto' (the default: read from the training data when training starts)"""

    def __post_init__(self) -> None:
        if self.variant not in TOKENIZERS:  # the registry itself, so a tokeniser registered later counts too
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {', '.join(TOKENIZERS)}")
        if self.pe not in PE_MODES:
            raise ValueError(f"unknown position encoding {self.pe!r}; choose one of {', '.join(PE_MODES)}")
        object.__setattr__(self, "groups", _checked_groups(self.variant, self.groups))
        if self.pe == "action-fourier" and self.groups != AUTO_GROUPS and self.action_tokens < 2:
            raise ValueError(f"pe 'action-fourier' needs several action tokens per step; variant {self.variant!r}"
                             f"{f' with groups {format_groups(self.groups)}' if self.groups else ''} has one")
        for name in ("n_layer", "n_head", "d_model", "context_len", "max_timestep"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.n_head:
            raise ValueError(f"d_model {self.d_model} is not divisible by n_head {self.n_head}")
        for name in ("embd_pdrop", "resid_pdrop", "attn_pdrop"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")

    @property
    def action_tokens(self) -> int:
        tokens = TOKENIZERS[self.variant].tokens
        if tokens is not None:
            return tokens
        if self.groups == AUTO_GROUPS:
            raise ValueError("groups 'auto' are not resolved yet: training resolves them from the dataset")
        return len(self.groups)

    @property
    def head_groups(self) -> tuple[tuple[int, ...], ...]:
        """The sub-action dimensions each categorical head reads jointly: the groups of variant
        grouped, else one head per sub-action."""
        if TOKENIZERS[self.variant].tokens is not None:
            return tuple((d,) for d in range(len(ACTION_NVEC)))
        if self.groups == AUTO_GROUPS:
            raise ValueError("groups 'auto' are not resolved yet: training resolves them from the dataset")
        return tuple(tuple(SUB_ACTIONS.index(name) for name in group) for group in self.groups)

    @property
    def tokens_per_step(self) -> int:
        return 2 + self.action_tokens  # return-to-go, state, action token(s)


def parse_groups(text: str) -> tuple[tuple[str, ...], ...] | str:
    """'turn+attack,move+strafe' -> (('turn', 'attack'), ('move', 'strafe')); 'auto' stays 'auto'."""
    text = text.strip()
    if text == AUTO_GROUPS:
        return AUTO_GROUPS
    return tuple(tuple(name.strip() for name in group.split("+")) for group in text.split(","))


def format_groups(groups) -> str:
    """The inverse of :func:`parse_groups`."""
    return groups if isinstance(groups, str) else ",".join("+".join(g) for g in groups)


def _checked_groups(variant: str, groups) -> tuple[tuple[str, ...], ...] | str | None:
    """Groups as a partition of SUB_ACTIONS, each group in dimension order and the groups by their
    first dimension (so 'move+strafe,attack+turn' equals 'turn+attack,move+strafe'), or 'auto'."""
    if TOKENIZERS[variant].tokens is not None:
        if groups is not None:
            raise ValueError(f"groups apply to variant grouped only; variant {variant!r} has fixed action tokens")
        return None
    if groups is None:
        return AUTO_GROUPS
    if isinstance(groups, str):
        groups = parse_groups(groups)
        if groups == AUTO_GROUPS:
            return AUTO_GROUPS
    valid = ", ".join(SUB_ACTIONS)
    try:
        groups = [group.split("+") if isinstance(group, str) else list(group) for group in groups]
    except TypeError:
        raise ValueError(f"groups must be 'auto', a string like 'turn+attack,move+strafe' or a list of lists of "
                         f"sub-action names ({valid}); got {groups!r}") from None
    seen: dict[str, int] = {}
    for i, group in enumerate(groups):
        if not group:
            raise ValueError(f"groups: group {i + 1} is empty; every group names at least one of {valid}")
        for name in group:
            if name not in SUB_ACTIONS:
                raise ValueError(f"groups: unknown sub-action {name!r}; valid names are {valid}")
            if name in seen:
                raise ValueError(f"groups: {name!r} is in more than one group; each sub-action belongs to exactly one")
            seen[name] = i
    missing = [name for name in SUB_ACTIONS if name not in seen]
    if missing:
        raise ValueError(f"groups {format_groups(groups)!r} leave out {', '.join(missing)}: the groups must be a "
                         f"partition of {valid} (a sub-action alone is a group of one)")
    ordered = [tuple(sorted(group, key=SUB_ACTIONS.index)) for group in groups]
    return tuple(sorted(ordered, key=lambda g: SUB_ACTIONS.index(g[0])))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig
    batch_size: int = 128
    learning_rate: float = 5e-3
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 0.1
    grad_clip: float = 1.0
    warmup: int = 2000
    warmup_unit: str = "steps"
    """'steps' (optimizer steps) or 'tokens' (action labels, as the original DT code counted)"""
    epochs: int = 5
    max_timesteps: int = 500_000
    """an epoch covers at most this many dataset steps: ``min(dataset steps, max_timesteps) // batch_size``
    optimizer steps, the windows drawn from the whole dataset. The thesis's 500k "timesteps of training
    data" is the size of its data: a dataset of that size (the original DT's ``num_steps`` cut a far larger
    replay buffer down to it; a corridor dataset is played to the size it is asked)"""
    sampler_mode: str = "dt-atari"
    in_memory: bool = True
    seed: int = 0
    device: str = "auto"
    bf16: str = "auto"
    """bf16 autocast: 'auto' (only where the hardware runs bf16 natively: AMX/AVX512-BF16 CPUs, bf16 CUDA), 'on', 'off'"""

    def __post_init__(self) -> None:
        if self.warmup_unit not in WARMUP_UNITS:
            raise ValueError(f"warmup_unit must be one of {', '.join(WARMUP_UNITS)}; got {self.warmup_unit!r}")
        if self.sampler_mode not in SAMPLER_MODES:
            raise ValueError(f"unknown sampler mode {self.sampler_mode!r}; choose one of {', '.join(SAMPLER_MODES)}")
        if self.bf16 not in BF16_MODES:
            raise ValueError(f"unknown bf16 mode {self.bf16!r}; choose one of {', '.join(BF16_MODES)}")
        if self.device not in DEVICES:
            raise ValueError(f"device must be one of {', '.join(DEVICES)}; got {self.device!r}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be in [0, {MAX_SEED}], got {self.seed}")
        for name in ("batch_size", "epochs", "max_timesteps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name, ok, bounds in (("learning_rate", 0 < self.learning_rate <= 1, "in (0, 1]"),
                                 ("weight_decay", 0 <= self.weight_decay <= 1, "in [0, 1]"),
                                 ("grad_clip", 0 < self.grad_clip, "> 0"), ("warmup", self.warmup >= 0, ">= 0")):
            if not ok:
                raise ValueError(f"{name} must be {bounds}, got {getattr(self, name)}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas}")
        if self.batch_size * self.model.context_len > MAX_BATCH_STEPS:
            raise ValueError(f"batch_size x context_len is {self.batch_size} x {self.model.context_len} steps per batch; "
                             f"at most {MAX_BATCH_STEPS}")


PRESETS: dict[str, dict] = {
    # thesis section 6.4.4.2
    "thesis": dict(model=dict(n_layer=8, n_head=8, d_model=128, context_len=60),
                   batch_size=128, learning_rate=5e-3, warmup=2000, epochs=5, max_timesteps=500_000),
    # one variant on ~100k timesteps in roughly half an hour on 2 CPU cores
    "cpu": dict(model=dict(n_layer=4, n_head=4, d_model=128, context_len=30),
                batch_size=64, learning_rate=1e-3, warmup=100, epochs=1, max_timesteps=100_000),
    # seconds, for tests
    "tiny": dict(model=dict(n_layer=2, n_head=2, d_model=32, context_len=8, embd_pdrop=0.0, resid_pdrop=0.0, attn_pdrop=0.0),
                 batch_size=16, learning_rate=1e-3, warmup=10, epochs=1, max_timesteps=5_000),
}


def preset_config(preset: str, *, variant: str = "baseline", pe: str = "standard", **overrides) -> TrainConfig:
    """A preset, then the variant and PE mode, then any field override (model fields included)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    base = dict(PRESETS[preset])
    model_kw = dict(base.pop("model"), variant=variant, pe=pe)
    model_fields = {f.name for f in dataclasses.fields(ModelConfig)}
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)} - {"model"}
    for key, value in overrides.items():
        if value is None:
            continue
        if key in model_fields:
            model_kw[key] = value
        elif key in train_fields:
            base[key] = value
        else:
            raise ValueError(f"unknown setting {key!r}; settings are {', '.join(sorted(model_fields | train_fields))}")
    return TrainConfig(model=ModelConfig(**model_kw), **base)
