"""The API's pydantic models: the requests (strict: no coercion between JSON types, and checked as a
whole: counts that must agree, exclusive fields, crons that fire, overrides that make a valid
TrainConfig), the bounded training overrides, the constrained field types they share (names,
choices, seeds, integers, finite numbers) and the one error body of every error response.

Every choice (variants, PE modes, presets, codecs, bf16 modes, warmup units, sampler modes) is the
owning package's own list, read when a request is validated and when the document is generated:
a tokeniser registered in ``training.config.TOKENIZERS`` is a variant here too."""

import dataclasses
from typing import Annotated, Any, Callable, Literal, Optional, Sequence, Union

from pydantic import (BaseModel, BeforeValidator, ConfigDict, Field, PrivateAttr, ValidationError, WrapValidator, field_validator,
                      model_serializer, model_validator)
from pydantic import Strict as StrictMode
from pydantic_core import InitErrorDetails, PydanticCustomError, core_schema

from datasets.names import NAME_PATTERN
from datasets.sampler import SAMPLER_MODES
from datasets.schema import ACTION_NVEC, CODECS, DEFAULT_CODEC, MAX_SEED, OBS_SHAPE
from services.schedules import parse_cron
from services.sessions import FRAME_BYTES
from training import config as training_config
from training.config import BF16_MODES, MAX_BATCH_STEPS, PE_MODES, PRESETS, WARMUP_UNITS, TrainConfig
from workers.policy_knobs import INFERENCE_MODES, MAX_TEMPERATURE


def _not_bool_or_str(value):
    if isinstance(value, (bool, str)):
        raise PydanticCustomError("int_type", "Input should be a valid integer")
    return value


def Integer(**bounds):  # noqa: N802 - a type
    """A bounded JSON integer: an int, or a number with no fractional part (``2.0`` is an integer to
    JSON Schema, so to the documented schema); never a string or a boolean."""
    return Annotated[int, Field(**bounds), StrictMode(False), BeforeValidator(_not_bool_or_str)]


def Real(**bounds):  # noqa: N802 - a type
    """A bounded finite JSON number (an integer stands for it; NaN and infinities do not)."""
    return Annotated[float, Field(allow_inf_nan=False, **bounds)]


@dataclasses.dataclass(frozen=True)
class OneOf:
    """``Annotated[str, OneOf(lambda: CHOICES)]``: one of the owning package's choices, read when a
    value is validated and when the schema is written (a string enum, as a ``Literal`` is); a value
    outside them is refused as a ``Literal`` refuses it (``literal_error``, "Input should be 'a' or 'b'")."""

    choices: Callable[[], Sequence[str]]

    def __get_pydantic_core_schema__(self, source: Any, handler) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(self._check)

    def __get_pydantic_json_schema__(self, schema: core_schema.CoreSchema, handler) -> dict:
        return {"enum": list(self.choices()), "type": "string"}

    def _check(self, value):
        choices = list(self.choices())
        if isinstance(value, str) and value in choices:
            return value
        expected = " or ".join(filter(None, [", ".join(map(repr, choices[:-1])), repr(choices[-1])]))
        raise PydanticCustomError("literal_error", "Input should be {expected}", {"expected": expected})


def refuse(field: str, message: str) -> ValidationError:
    """The 422 of a check on the request as a whole, placed at ``field`` (a model validator's own
    errors would be placed at the body)."""
    return ValidationError.from_exception_data("request", [InitErrorDetails(
        type=PydanticCustomError("value_error", "{message}", {"message": message}), loc=(field,), input=None)])


def _variants() -> Sequence[str]:
    return tuple(training_config.TOKENIZERS)  # looked up each time: a tokeniser registered later is a variant too


Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=64, description="1-64 of [a-z0-9_-], starting with a letter or digit")]
Variant = Annotated[str, OneOf(_variants)]
PE = Annotated[str, OneOf(lambda: PE_MODES)]
Preset = Annotated[str, OneOf(lambda: tuple(PRESETS))]
SubAction = Annotated[str, OneOf(lambda: training_config.SUB_ACTIONS)]
Groups = Union[Annotated[str, Field(max_length=64)],
               Annotated[list[Annotated[list[SubAction], Field(min_length=1, max_length=4)]], Field(min_length=1, max_length=4)]]
Codec = Annotated[str, OneOf(lambda: CODECS)]


InferenceMode = Annotated[str, OneOf(lambda: INFERENCE_MODES)]
WarmupUnit = Annotated[str, OneOf(lambda: WARMUP_UNITS)]
SamplerMode = Annotated[str, OneOf(lambda: SAMPLER_MODES)]
Bf16Mode = Annotated[str, OneOf(lambda: BF16_MODES)]
Finite = Real(ge=-1e4, le=1e4)


def _in_one_error(message: str) -> WrapValidator:
    """One error at the field itself for a union that failed every member (pydantic lists one per
    member, at a location that names its internal tag: ``target_rtg.constrained-float``)."""
    def validate(value, handler):
        try:
            return handler(value)
        except ValidationError:
            raise PydanticCustomError("value_error", message) from None
    return WrapValidator(validate)


Target = Annotated[Union[Finite, Literal["auto"]], _in_one_error("a number in [-10000, 10000], or 'auto'")]
Seed = Integer(ge=0, le=MAX_SEED)
Base64 = Annotated[str, Field(json_schema_extra={"format": "byte"})]  # decoded (422 if it is not base64) by the routes
SubActions = Annotated[list[Integer()], Field(json_schema_extra={  # ranges checked by ActRequest, which names the action
    "minItems": len(ACTION_NVEC), "maxItems": len(ACTION_NVEC),
    "prefixItems": [{"type": "integer", "minimum": 0, "maximum": n - 1} for n in ACTION_NVEC]})]
Probability = Real(ge=0, le=1)


class Strict(BaseModel):
    """Unknown fields are refused, and so is every coercion between JSON types: ``"10"`` is not an
    integer, ``true`` not a number, ``0`` not a boolean (an integer still stands for a number, and
    ``2.0`` for an integer, as in JSON Schema)."""

    model_config = ConfigDict(extra="forbid", strict=True)


# --- errors --------------------------------------------------------------------------------------
class ValidationItem(BaseModel):
    loc: list[Union[str, int]] = Field(description="where: ['body', field, ...], ['query', name] or ['path', name]")
    msg: str
    type: str


class ErrorResponse(BaseModel):
    """The body of every error response: `detail` is a message, or the list of what is wrong where
    (always so for 422, and for a 409 on a taken name)."""

    detail: Union[str, list[ValidationItem]]


class Readiness(BaseModel):
    """/readyz: 200 when every check holds, else 503."""

    status: Literal["ready", "not ready"]
    checks: dict[str, bool]


# --- requests ------------------------------------------------------------------------------------
class RolloutRequest(Strict):
    dataset: Name = Field(description="name of the dataset to create")
    policy: str = Field("deadly-corridor-appo", max_length=64, description="an exported APPO policy or 'random'")
    steps: Integer(ge=1) = Field(description="whole-episode steps to commit at least (at most settings: max_rollout_steps)")
    workers: Integer(ge=0) = Field(2, description="Ray rollout actors (0: one worker inside the job; at most settings: "
                                                  "max_rollout_workers)")
    envs_per_worker: Integer(ge=1, le=64) = 4
    seed: Seed = 0
    greedy: bool = False
    temperature: Real(gt=0, le=MAX_TEMPERATURE) = 1.0
    epsilon: Probability = 0.0
    episode_epsilons: list[Probability] = Field(
        default_factory=list, max_length=16, description="each episode draws its epsilon from these (exclusive with epsilon)")
    codec: Codec = DEFAULT_CODEC
    shard_steps: Integer(ge=16, le=1_000_000) = Field(20_000, description="a worker starts a new shard after this many steps")
    inference: InferenceMode = Field("exact", description="the expert's numerics: exact (fp32; a recipe replays byte for byte) "
                                     "or fast (bf16 where the CPU runs it natively; other actions, recorded in the manifest)")

    @model_validator(mode="after")
    def _one_epsilon(self):
        if self.episode_epsilons and self.epsilon:
            raise refuse("episode_epsilons", "give epsilon or episode_epsilons, not both")
        return self


# TrainConfig/ModelConfig fields that a request sets elsewhere, or that are the server's to choose
_NOT_OVERRIDES = {
    "variant": "'variant' is a request field, not an override",
    "pe": "'pe' is a request field, not an override",
    "seed": "'seed' is a request field, not an override",
    "groups": "'groups' is a request field, not an override",
    "device": "'device' is the server's to choose (settings: training_gpus), not an override",
    "betas": "'betas' is not an override the API takes (the preset's AdamW betas are used)",
    "model": "'model' is not an override: give its fields (n_layer, d_model, ...) directly",
}


class TrainingOverrides(Strict):
    """Fields of the preset's TrainConfig/ModelConfig to change, each bounded; an absent (or null) one
    keeps the preset's value. How they combine is checked too: d_model divisible by n_head, and
    batch_size x context_len at most MAX_BATCH_STEPS."""

    # ModelConfig
    n_layer: Optional[Integer(ge=1, le=24)] = Field(None, description="transformer blocks")
    n_head: Optional[Integer(ge=1, le=32)] = Field(None, description="attention heads per block (d_model must be divisible by it)")
    d_model: Optional[Integer(ge=8, le=1024)] = Field(None, description="token width")
    context_len: Optional[Integer(ge=1, le=200)] = Field(None, description="K: steps per context window")
    max_timestep: Optional[Integer(ge=1, le=100_000)] = Field(None, description="size of the global timestep embedding")
    embd_pdrop: Optional[Real(ge=0, lt=1)] = Field(None, description="embedding dropout")
    resid_pdrop: Optional[Real(ge=0, lt=1)] = Field(None, description="residual dropout")
    attn_pdrop: Optional[Real(ge=0, lt=1)] = Field(None, description="attention dropout")
    # TrainConfig
    batch_size: Optional[Integer(ge=1, le=4096)] = Field(None, description=f"context windows per batch (batch_size x context_len "
                                                                           f"at most {MAX_BATCH_STEPS:,})")
    learning_rate: Optional[Real(gt=0, le=1)] = Field(None, description="peak learning rate")
    weight_decay: Optional[Real(ge=0, le=1)] = Field(None, description="AdamW weight decay")
    grad_clip: Optional[Real(gt=0, le=1000)] = Field(None, description="gradient-norm clip")
    warmup: Optional[Integer(ge=0, le=10_000_000)] = Field(None, description="warmup length, in warmup_unit")
    warmup_unit: Optional[WarmupUnit] = Field(None, description="optimizer steps, or tokens (action labels)")
    epochs: Optional[Integer(ge=1, le=1000)] = Field(None, description="passes over the (capped) dataset")
    max_timesteps: Optional[Integer(ge=1, le=100_000_000)] = Field(None, description="an epoch covers at most this many dataset steps (windows come from all of them)")
    sampler_mode: Optional[SamplerMode] = Field(None, description="how context windows are drawn")
    in_memory: Optional[bool] = Field(None, description="load the dataset's frames into memory first")
    bf16: Optional[Bf16Mode] = Field(None, description="bf16 autocast ('auto': where it runs natively)")

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data):
        """An unknown key is refused naming it and the valid ones (before the per-field checks)."""
        if isinstance(data, dict):
            for key in data:
                if key in _NOT_OVERRIDES:
                    raise ValueError(_NOT_OVERRIDES[key])
                if key not in cls.model_fields:
                    raise ValueError(f"unknown setting {key!r}; settings are {', '.join(sorted(cls.model_fields))}")
        return data

    @model_serializer(mode="wrap")
    def _given_only(self, handler):
        """Only the overrides given: what ``preset_config(**overrides)`` takes, and what the job records."""
        return {k: v for k, v in handler(self).items() if v is not None}


class TrainingRequest(Strict):
    dataset: Name
    variant: Variant = "msat"
    pe: PE = "standard"
    preset: Preset = "cpu"
    seed: Seed = 0
    groups: Optional[Groups] = Field(None, description="variant grouped only: the sub-actions of each token, a partition of turn, "
                                     "move, strafe, attack ('turn+attack,move+strafe' or [['turn', 'attack'], ['move', 'strafe']]), "
                                     "or 'auto' (the default: from the dataset's action structure, GET /v1/datasets/{name}/actions)")
    name: Optional[Name] = Field(None, description="model name (default: <variant>-<pe>-<random>)")
    overrides: TrainingOverrides = Field(default_factory=TrainingOverrides, description="bounded TrainConfig/ModelConfig fields")
    _config: Optional[TrainConfig] = PrivateAttr(None)

    @model_validator(mode="after")
    def _makes_a_config(self):
        """TrainingOverrides typed and bounded each override; how they combine with the preset is
        TrainConfig's to say (d_model divisible by n_head, batch_size x context_len, ...)."""
        try:
            training_config.ModelConfig(variant=self.variant, pe=self.pe, groups=self.groups)
        except ValueError as exc:
            raise refuse("groups", str(exc)) from None
        try:
            self._config = training_config.preset_config(self.preset, variant=self.variant, pe=self.pe, seed=self.seed,
                                                         groups=self.groups, **self.overrides.model_dump())
        except (ValueError, TypeError, ArithmeticError) as exc:
            raise refuse("overrides", str(exc)) from None
        return self

    @property
    def config(self) -> TrainConfig:
        """The TrainConfig this request trains (made when it was validated)."""
        return self._config


class EvaluationRequest(Strict):
    model: Name
    episodes: Integer(ge=1) = Field(10, description="at most settings: max_eval_episodes")
    target_rtg: Target = "auto"
    seed: Seed = 0
    greedy: bool = False
    record: Integer(ge=0, le=10) = Field(0, description="keep the first K episodes as MP4 replays (at most the episodes)")

    @model_validator(mode="after")
    def _record_at_most_episodes(self):
        if self.record > self.episodes:
            raise refuse("record", f"record {self.record} is more than the {self.episodes} episodes")
        return self


class AnalysisRequest(Strict):
    model: Name = Field(description="a trained Decision Transformer")
    episodes: Integer(ge=1, le=20) = 1
    seed: Seed = 0
    target_rtg: Target = "auto"
    heatmap_steps: Integer(ge=1, le=60) = Field(4, description="steps of the last context in the heatmaps (at most the model's context)")


def _exactly_one(a: str, a_type: str, b: str, b_type: str) -> dict:
    """JSON Schema for "exactly one of a and b" (the other absent or null)."""
    return {"oneOf": [{"required": [a], "properties": {a: {"type": a_type}, b: {"type": "null"}}},
                      {"required": [b], "properties": {b: {"type": b_type}, a: {"type": "null"}}}]}


class ScheduleRequest(Strict):
    model_config = ConfigDict(json_schema_extra={"allOf": [_exactly_one("model", "string", "latest_variant", "string"),
                                                           _exactly_one("cron", "string", "interval_s", "number")]})

    model: Optional[Name] = Field(None, description="a model name; or give latest_variant")
    latest_variant: Optional[Variant] = Field(None, description="evaluate the newest Decision Transformer of this variant")
    cron: Optional[str] = Field(None, max_length=100, description="5-field crontab, UTC, firing within 5 years; or give interval_s")
    interval_s: Optional[Real(gt=0, le=366 * 86400)] = Field(None, description="at least settings: min_schedule_interval_s")
    episodes: Integer(ge=1) = Field(10, description="at most settings: max_eval_episodes")
    target_rtg: Target = "auto"
    seed: Seed = 0

    @field_validator("cron")
    @classmethod
    def _fires(cls, cron: Optional[str]) -> Optional[str]:
        if cron is not None:
            try:
                parse_cron(cron)
            except ValueError as exc:
                raise PydanticCustomError("value_error", "{message}", {"message": str(exc)}) from None
        return cron

    @model_validator(mode="after")
    def _one_of_each(self):
        if (self.model is None) == (self.latest_variant is None):
            raise ValueError("give exactly one of model and latest_variant")
        if (self.cron is None) == (self.interval_s is None):
            raise ValueError("give exactly one of cron and interval_s")
        return self


class SessionRequest(Strict):
    model: Name
    target_rtg: Target = "auto"
    greedy: bool = False
    seed: Seed = 0


class StepRequest(Strict):
    frame: Base64 = Field(description=f"base64 of {FRAME_BYTES} bytes: uint8 {'x'.join(map(str, OBS_SHAPE))} CHW")
    reward: Finite = Field(0.0, description="scaled reward of the previous action (ignored on the first step)")


class ActRequest(Strict):
    model: Name
    frames: list[Base64] = Field(min_length=1, max_length=200, description="base64 frames, oldest first (at most the model's context)")
    actions: list[SubActions] = Field(default_factory=list, description="the actions taken after each frame but the last "
                                                                        "(turn, move, strafe, attack)")
    rewards: list[Finite] = Field(default_factory=list, description="the reward of each of those actions")
    target_rtg: Target = "auto"
    timestep: Integer(ge=0, le=100_000) = Field(0, description="episode step of the first frame")
    greedy: bool = True

    @model_validator(mode="after")
    def _a_whole_context(self):
        """One action and one reward per frame but the last, each action within ACTION_NVEC (the
        model's context length is the route's to check)."""
        n = len(self.frames)
        if len(self.actions) != n - 1 or len(self.rewards) != n - 1:
            raise refuse("actions", f"give {n - 1} actions and {n - 1} rewards for {n} frames (one per frame but the last)")
        for i, a in enumerate(self.actions):
            if len(a) != len(ACTION_NVEC) or any(not 0 <= v < k for v, k in zip(a, ACTION_NVEC)):
                ranges = ", ".join(f"0..{k - 1}" for k in ACTION_NVEC)
                raise refuse("actions", f"actions[{i}] = {a}: expected {len(ACTION_NVEC)} sub-actions, in {ranges}")
        return self
