"""Server settings: pydantic-settings, environment prefix ``CORRIDOR_`` (see the README's table).

One ``Settings`` object is built at start-up (``corridor serve`` passes its flags in as
overrides) and handed to ``create_app``; nothing else of the server reads the environment, but
``workers.policy_registry``, which reads ``CORRIDOR_POLICY_REGISTRY`` too (rollout workers run
without the server's settings).
"""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services import limits

Scope = Literal["read", "write"]
SECRET_SETTINGS = frozenset({"tokens"})  # never echoed in an error
# every placeholder token of deploy/k8s/examples starts with it; the server refuses such a token
PLACEHOLDER_TOKEN_PREFIX = "replace-me"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CORRIDOR_", extra="ignore")

    host: str = "127.0.0.1"
    """address uvicorn binds; anything but loopback must be asked for"""
    port: int = Field(8000, ge=0, le=65535)
    home: Path = Path("var")
    """data root: datasets/, models/ (trained Decision Transformers) and the default database"""
    database_url: str | None = None
    """sqlite:///PATH (default: sqlite:///<home>/corridor.db)"""
    ray_address: str | None = None
    """Ray cluster to run jobs on (e.g. 'auto' or 'ray://head:10001'); empty: an embedded local Ray"""
    tokens: dict[str, Scope] = Field(default_factory=dict)
    """bearer token -> 'read' (GET, inference) or 'write' (also jobs and schedules), as JSON;
    empty: one write token is generated at start-up and printed"""
    policy_registry: Path | None = None
    """exported APPO policies (default: the project's models/policies)"""
    session_ttl_s: float = Field(600.0, gt=0)
    """an inference session unused this long is closed"""
    max_sessions: int = Field(64, ge=1)
    """inference sessions open at once, in all (429 with Retry-After beyond it)"""
    max_sessions_per_token: int = Field(16, ge=1)
    """inference sessions one token may have open at once (429 with Retry-After beyond it)"""
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1024)
    """request bodies above this get 413 (a 60-frame base64 /v1/act is ~2.3 MB)"""
    max_running_jobs: int = Field(1, ge=1)
    """jobs that run at once (one request may take half the memory); later ones wait in the queue"""
    max_queued_jobs: int = Field(16, ge=0)
    """jobs waiting beyond this get 429 with Retry-After"""
    max_rollout_steps: int = Field(2_000_000, ge=1)
    max_rollout_workers: int = Field(default_factory=limits.default_max_rollout_workers, ge=1)
    """rollout workers (processes) one request may ask for (default: one per core, at least 2, as memory allows)"""
    max_envs_per_request: int = Field(default_factory=limits.default_max_envs_per_request, ge=1)
    """environments one request may ask for in all, workers x envs_per_worker (default: 16 per core, as half
    the memory allows at ~680 MB per worker and ~25 MB per environment)"""
    max_eval_episodes: int = Field(1000, ge=1)
    max_schedules: int = Field(32, ge=1)
    """evaluation schedules that may exist at once"""
    training_gpus: float = Field(0, ge=0)
    """GPUs a training job's actor asks Ray for (0: CPU; with a GPU there, device 'auto' uses it)"""
    eval_workers: int = Field(1, ge=1)
    """processes one evaluation job plays its episodes in"""
    min_schedule_interval_s: float = Field(1.0, gt=0)
    torch_threads: int | None = Field(1, ge=1, le=256)
    """intra-op threads of each inference forward pass (None: torch's, one per core). 1 because, measured
    with benchmarks/bench_serving.py on 2 cores when micro-batching came (e7617b5): one client steps as
    fast with 1 as with 2, 8 concurrent clients get 1.4x the steps/s (two 1-thread batches run side by
    side), and beside a process burning a core p99 stays ~13 ms against ~20 ms (2 threads wait on the
    preempted one); on an AVX2-only EPYC, both in one sitting, 8 clients got 223 against 158 steps/s and
    p99 beside the neighbour was 21.5 against 22.2 ms (the README's "Measured" section)"""
    batch_wait_ms: float = Field(2.0, ge=0, le=1000)
    """how long a session step (or /v1/act) may wait for concurrent ones of its model to share its forward pass"""
    job_poll_s: float = Field(0.5, gt=0)
    """how often the server reads a running job's progress"""
    job_cancel_grace_s: float = Field(120.0, gt=0)
    """how long a cancelled rollout or training may take to stop cleanly (commit its episodes, write its
    checkpoint) before its process is killed: one whose actor never started (waiting for a GPU the
    cluster lacks) or that hangs would otherwise hold its running slot for good"""

    @model_validator(mode="after")
    def _evaluations_within_the_request_limit(self) -> "Settings":
        if self.eval_workers > self.max_envs_per_request:
            raise ValueError(f"eval_workers {self.eval_workers} is more than max_envs_per_request {self.max_envs_per_request}: "
                             f"an evaluation plays at least one environment per worker")
        return self

    @field_validator("tokens")
    @classmethod
    def _tokens_real_and_long_enough(cls, tokens: dict[str, Scope]) -> dict[str, Scope]:
        for token in tokens:
            if token.lower().startswith(PLACEHOLDER_TOKEN_PREFIX):
                raise ValueError(f"a token starts with {PLACEHOLDER_TOKEN_PREFIX!r}, an example's placeholder: replace it "
                                 f"with a random token of your own (e.g. openssl rand -hex 24)")
            if len(token) < 16:
                raise ValueError("every token must have at least 16 characters")
        return tokens

    def database_path(self) -> Path:
        url = self.database_url or f"sqlite:///{self.home / 'corridor.db'}"
        if not url.startswith("sqlite:///"):
            raise ValueError(f"CORRIDOR_DATABASE_URL {url!r}: only sqlite:///PATH is supported")
        return Path(url[len("sqlite:///"):])

    def with_generated_token(self) -> tuple["Settings", str | None]:
        """If no token is configured, add a random write token and return it (to print once)."""
        if self.tokens:
            return self, None
        token = secrets.token_urlsafe(24)
        return self.model_copy(update={"tokens": {token: "write"}}), token


def load_settings(**overrides) -> Settings:
    """``Settings`` from the environment and ``overrides`` (a command's flags). A bad one is a
    ValueError in one line naming it as it was set (``--port`` or ``CORRIDOR_PORT``), what is wrong
    and the value given (never a token)."""
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    def name(field: str) -> str:
        return f"--{field.replace('_', '-')}" if field in overrides else f"CORRIDOR_{field.upper()}"

    if os.environ.get("RAY_AUTH_TOKEN", "").lower().startswith(PLACEHOLDER_TOKEN_PREFIX):  # Ray's own variable, read by ray.init
        raise ValueError(f"bad settings: RAY_AUTH_TOKEN starts with {PLACEHOLDER_TOKEN_PREFIX!r}, an example's placeholder: "
                         f"replace it with the cluster's token (`ray get-auth-token` on the head)")
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        problems = []
        for error in exc.errors():
            field = str(error["loc"][0]) if error["loc"] else ""
            what = error["msg"].removeprefix("Value error, ")  # a validator's own words
            if not field:  # a check across settings: its message names them
                problems.append(what)
                continue
            given = "" if field in SECRET_SETTINGS else f" (got {error['input']!r})"
            problems.append(f"{name(field)}: {what}{given}")
        raise ValueError("bad settings: " + "; ".join(problems)) from None
    except SettingsError as exc:  # a variable holding JSON (CORRIDOR_TOKENS) that is not JSON
        found = re.search(r'field "(\w+)"', str(exc))
        field = found.group(1) if found else ""
        example = """ (e.g. '{"<token of 16+ characters>": "write"}')""" if field == "tokens" else ""
        raise ValueError(f"bad settings: {name(field) if field else 'a CORRIDOR_ variable'} is not valid JSON{example}") from None
