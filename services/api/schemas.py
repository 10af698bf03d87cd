"""The API's pydantic request models and the constrained field types they share (names, variants, seeds)."""

from typing import Annotated, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, model_validator

from datasets.names import NAME_PATTERN
from datasets.schema import OBS_SHAPE
from services.sessions import FRAME_BYTES

Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=64, description="1-64 of [a-z0-9_-], starting with a letter or digit")]
Variant = Literal["baseline", "mat", "msat"]
PE = Literal["standard", "none", "action-fourier"]
Preset = Literal["tiny", "cpu", "thesis"]
Finite = Annotated[float, Field(ge=-1e4, le=1e4, allow_inf_nan=False)]
Target = Union[Finite, Literal["auto"]]
Seed = Annotated[int, Field(ge=0, le=2**31 - 1)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RolloutRequest(Strict):
    dataset: Name = Field(description="name of the dataset to create")
    policy: str = Field("deadly-corridor-appo", max_length=64, description="an exported APPO policy or 'random'")
    steps: int = Field(ge=1, description="whole-episode steps to commit at least")
    workers: int = Field(2, ge=0, description="Ray rollout actors (0: one worker inside the job)")
    envs_per_worker: int = Field(4, ge=1, le=64)
    seed: Seed = 0
    greedy: bool = False
    temperature: float = Field(1.0, gt=0, le=100)
    epsilon: float = Field(0.0, ge=0, le=1)
    episode_epsilons: list[Annotated[float, Field(ge=0, le=1)]] = Field(
        default_factory=list, max_length=16, description="each episode draws its epsilon from these (exclusive with epsilon)")
    codec: Literal["zstd", "lz4", "gzip", "none"] = "zstd"
    shard_steps: int = Field(20_000, ge=16, le=1_000_000, description="a worker starts a new shard after this many steps")


class TrainingRequest(Strict):
    dataset: Name
    variant: Variant = "msat"
    pe: PE = "standard"
    preset: Preset = "cpu"
    seed: Seed = 0
    name: Optional[Name] = Field(None, description="model name (default: <variant>-<pe>-<random>)")
    overrides: dict[str, Union[bool, int, float, str]] = Field(default_factory=dict, description="any TrainConfig/ModelConfig field")


class EvaluationRequest(Strict):
    model: Name
    episodes: int = Field(10, ge=1)
    target_rtg: Target = "auto"
    seed: Seed = 0
    greedy: bool = False


class ScheduleRequest(Strict):
    model: Optional[Name] = Field(None, description="a model name; or give latest_variant")
    latest_variant: Optional[Variant] = Field(None, description="evaluate the newest Decision Transformer of this variant")
    cron: Optional[str] = Field(None, max_length=100, description="5-field crontab, UTC; or give interval_s")
    interval_s: Optional[float] = Field(None, gt=0, le=366 * 86400)
    episodes: int = Field(10, ge=1)
    target_rtg: Target = "auto"
    seed: Seed = 0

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
    frame: str = Field(description=f"base64 of {FRAME_BYTES} bytes: uint8 {'x'.join(map(str, OBS_SHAPE))} CHW")
    reward: float = Field(0.0, description="scaled reward of the previous action (ignored on the first step)", allow_inf_nan=False,
                          ge=-1e4, le=1e4)


class ActRequest(Strict):
    model: Name
    frames: list[str] = Field(min_length=1, max_length=200, description="base64 frames, oldest first")
    actions: list[list[int]] = Field(default_factory=list, description="the actions taken after each frame but the last")
    rewards: list[Finite] = Field(default_factory=list, description="the reward of each of those actions")
    target_rtg: Target = "auto"
    timestep: int = Field(0, ge=0, le=100_000, description="episode step of the first frame")
    greedy: bool = True
