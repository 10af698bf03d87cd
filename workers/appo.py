"""Training the APPO expert with Sample Factory 2.1.1 on ``doom_deadly_corridor``.

This module owns the launch of Sample Factory: it turns an :class:`AppoTrainConfig` into Sample
Factory's own arguments, registers its ViZDoom components through its own API, and guards the
traps this stack has (see ``../shared/reference/FINDINGS.md``):

* torch >= 2.6 loads checkpoints weights-only, which rejects the numpy scalars Sample Factory
  stores, so a "resumed" run silently restarts from zero. We switch the default back for the
  training processes (they only ever load checkpoints they wrote themselves).
* ``--train_for_seconds`` is never counted by Sample Factory: we do not expose it.
* A process started in the background from a non-interactive shell inherits SIGINT as ignored,
  and SIGTERM kills the runner without saving. We restore SIGINT and turn SIGTERM into the same
  clean stop, so both save a final checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
from pathlib import Path

SF_ENV_NAME = "doom_deadly_corridor"


@dataclasses.dataclass(frozen=True)
class AppoTrainConfig:
    frames: int
    """stop after this many environment frames (Sample Factory counts frames = 4 x agent steps)"""
    out: Path
    """Sample Factory's train_dir; the experiment lives in ``out/experiment``"""
    experiment: str = "deadly_corridor_appo"
    """experiment name inside ``out``"""
    resume: bool = False
    """continue the experiment in ``out`` from its latest checkpoint"""
    workers: int = 2
    """rollout worker processes"""
    envs_per_worker: int = 8
    """environments per rollout worker (must be even: Sample Factory splits them in two)"""
    batch_size: int = 1024
    """learner batch size, in agent steps"""
    rollout: int = 32
    """rollout length per trajectory"""
    device: str = "auto"
    """``cpu``, ``gpu`` or ``auto`` (gpu when CUDA is available)"""
    seed: int | None = None
    """Sample Factory's global seed (None: random)"""
    save_every_sec: int = 120
    """periodic checkpoint interval"""

    def __post_init__(self) -> None:
        if self.frames <= 0:
            raise ValueError(f"frames must be positive, got {self.frames}")
        if self.envs_per_worker % 2:
            raise ValueError(f"envs_per_worker must be even (Sample Factory splits envs in 2), got {self.envs_per_worker}")
        if self.device not in ("auto", "cpu", "gpu"):
            raise ValueError(f"device must be one of auto, cpu, gpu; got {self.device!r}")

    @property
    def experiment_dir(self) -> Path:
        return self.out / self.experiment


def resolved_device(device: str) -> str:
    if device != "auto":
        return device
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def sample_factory_argv(config: AppoTrainConfig) -> list[str]:
    argv = [
        f"--env={SF_ENV_NAME}",
        "--algo=APPO",
        f"--train_dir={config.out}",
        f"--experiment={config.experiment}",
        f"--train_for_env_steps={config.frames}",
        f"--num_workers={config.workers}",
        f"--num_envs_per_worker={config.envs_per_worker}",
        f"--batch_size={config.batch_size}",
        f"--rollout={config.rollout}",
        f"--device={resolved_device(config.device)}",
        f"--save_every_sec={config.save_every_sec}",
        "--restart_behavior=resume" if config.resume else "--restart_behavior=overwrite",
        "--with_wandb=False",
    ]
    if config.seed is not None:
        argv.append(f"--seed={config.seed}")
    return argv


def _raise_keyboard_interrupt(signum, frame):  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt(f"signal {signum}")


def install_stop_handlers() -> None:
    """SIGINT and SIGTERM both end the run the way Ctrl-C does: final checkpoint, then exit."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)


def train(config: AppoTrainConfig) -> int:
    """Run Sample Factory in this process (it spawns its own workers). Returns its status code."""
    if config.experiment_dir.exists() and not config.resume:
        raise FileExistsError(
            f"{config.experiment_dir} already holds an experiment; pass --resume to continue it "
            "or choose another --out"
        )
    if config.resume and not config.experiment_dir.exists():
        raise FileNotFoundError(f"--resume given but {config.experiment_dir} does not exist")
    # Spawned Sample Factory processes inherit this environment.
    os.environ["TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"] = "1"
    from sample_factory.train import run_rl
    from sf_examples.vizdoom.train_vizdoom import parse_vizdoom_cfg, register_vizdoom_components

    register_vizdoom_components()
    cfg = parse_vizdoom_cfg(argv=sample_factory_argv(config))
    install_stop_handlers()
    return run_rl(cfg)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Train the APPO expert (Sample Factory)")
    parser.add_argument("--frames", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--seed", type=int, default=None)
    args = parser.parse_args()
    sys.exit(train(AppoTrainConfig(frames=args.frames, out=args.out, resume=args.resume, seed=args.seed)))
