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
  clean stop, so both save a final checkpoint; whatever is left afterwards (vizdoom engines
  ignore SIGTERM) is killed. :func:`stop` does this from another process through a pid file.
* Sample Factory's saved config silently overrides flags on resume; we refuse a resume whose
  settings disagree with the saved ones instead.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from workers.env import SF_ENV_NAME

log = logging.getLogger(__name__)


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
    stop_grace_sec: float = 60.0
    """after a stop request, kill what is still running after this long"""

    def __post_init__(self) -> None:
        if self.frames <= 0:
            raise ValueError(f"frames must be positive, got {self.frames}")
        for name in ("workers", "envs_per_worker", "batch_size", "rollout", "save_every_sec"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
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


class StopRequest:
    """SIGINT/SIGTERM handling for a training run.

    The first signal asks Sample Factory to stop the way it does when the frame budget is reached
    (``Runner._stop_training``: final checkpoint, components stopped and joined); a timer on the
    runner's event loop picks the request up. If the run has not ended ``grace`` seconds later,
    its child processes are killed so the joins return. A second signal interrupts at once.
    """

    def __init__(self, grace: float = 60.0):
        self.grace = grace
        self.requested = threading.Event()

    def handle(self, signum, frame) -> None:  # noqa: ARG002 - signal handler signature
        if self.requested.is_set():
            raise KeyboardInterrupt(f"second signal {signum}")
        log.info("signal %d: stopping after a final checkpoint (again to interrupt at once)", signum)
        self.requested.set()
        watchdog = threading.Timer(self.grace, reap_children)
        watchdog.daemon = True
        watchdog.start()

    def install(self) -> None:
        # A background job from a non-interactive shell starts with SIGINT ignored: take it back.
        signal.signal(signal.SIGINT, self.handle)
        signal.signal(signal.SIGTERM, self.handle)

    def attach(self, runner) -> None:
        from signal_slot.signal_slot import EventLoopObject, Timer

        request = self.requested

        class StopPoller(EventLoopObject):  # signal_slot connects only methods of its own objects
            def poll(self) -> None:
                if request.is_set():
                    runner._stop_training()

        self._poller = StopPoller(runner.event_loop, "corridor_stop_poller")
        timer = Timer(runner.event_loop, 0.5)
        timer.timeout.connect(self._poller.poll)
        runner.timers.append(timer)  # stopped with the others by _stop_training


def pid_file_of(out: Path, experiment: str) -> Path:
    # beside the experiment, not in it: Sample Factory may recreate the experiment directory
    return Path(out) / f".{experiment}.corridor.pid"
# Settings a resumed run must share with the run it continues (frames and device may change).
RESUME_MUST_MATCH = {"workers": "num_workers", "envs_per_worker": "num_envs_per_worker", "batch_size": "batch_size", "rollout": "rollout"}


def check_resume_matches(config: AppoTrainConfig) -> None:
    """A resumed run that disagrees with the run it continues is an error, not a silent override."""
    saved_path = config.experiment_dir / "config.json"
    if not saved_path.is_file():
        raise FileNotFoundError(f"--resume given but {saved_path} does not exist")
    saved = json.loads(saved_path.read_text())
    for ours, theirs in RESUME_MUST_MATCH.items():
        if saved.get(theirs) != getattr(config, ours):
            raise ValueError(
                f"--resume: {ours.replace('_', '-')}={getattr(config, ours)} but the experiment in "
                f"{config.experiment_dir} was trained with {saved.get(theirs)}; pass the same value or train anew"
            )
    if config.seed is not None and saved.get("seed") != config.seed:
        raise ValueError(f"--resume: seed={config.seed} but the experiment was started with seed {saved.get('seed')}")


class ProgressReport:
    """Logs frames, frames/s, the average return and an ETA every ``interval`` seconds.

    Registered with the runner as a Sample Factory ``AlgoObserver`` (see :func:`train`)."""

    def __init__(self, target_frames: int, interval: float = 10.0):
        self.target = target_frames
        self.interval = interval
        self._last_report = 0.0
        self._first: tuple[float, int] | None = None

    def on_training_step(self, runner, training_iteration_since_resume: int) -> None:
        now = time.time()
        frames = sum(runner.env_steps.values()) if runner.env_steps else 0
        if self._first is None:
            self._first = (now, frames)
        if now - self._last_report < self.interval:
            return
        self._last_report = now
        t0, f0 = self._first
        fps = (frames - f0) / max(now - t0, 1e-9)
        rewards = runner.policy_avg_stats.get("reward", [[]])[0]
        ret = f"{float(np.mean(rewards)):.2f}" if len(rewards) else "n/a"
        eta = (self.target - frames) / fps if fps > 0 else float("inf")
        log.info("frames %s/%s (%.1f%%)  %.0f frames/s  return %s  ETA %s", f"{frames:,}", f"{self.target:,}",
                 100 * frames / self.target, fps, ret, _fmt_seconds(eta))


def _fmt_seconds(s: float) -> str:
    if s == float("inf"):
        return "?"
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s"


def reap_children(grace: float = 5.0) -> list[int]:
    """Kill whatever this process started and left behind (vizdoom engines ignore SIGTERM)."""
    import psutil

    def ours(c) -> bool:
        try:  # multiprocessing's resource tracker ends by itself when we exit; killing it hangs the exit
            return "resource_tracker" not in " ".join(c.cmdline())
        except psutil.Error:
            return False

    children = [c for c in psutil.Process().children(recursive=True) if ours(c)]
    for c in children:
        try:
            c.terminate()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(children, timeout=grace)
    for c in alive:
        try:
            c.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(alive, timeout=grace)
    return [c.pid for c in children]


def train(config: AppoTrainConfig) -> int:
    """Run Sample Factory in this process (it spawns its own workers). Returns its status code."""
    if config.experiment_dir.exists() and not config.resume:
        raise FileExistsError(
            f"{config.experiment_dir} already holds an experiment; pass --resume to continue it "
            "or choose another --out"
        )
    if config.resume:
        check_resume_matches(config)
    # Spawned Sample Factory processes inherit this environment.
    os.environ["TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"] = "1"
    from sample_factory.algo.utils.misc import ExperimentStatus
    from sample_factory.train import make_runner
    from sf_examples.vizdoom.train_vizdoom import parse_vizdoom_cfg, register_vizdoom_components

    register_vizdoom_components()
    cfg = parse_vizdoom_cfg(argv=sample_factory_argv(config))
    stop_request = StopRequest(grace=config.stop_grace_sec)
    stop_request.install()
    config.out.mkdir(parents=True, exist_ok=True)
    pid_file = pid_file_of(config.out, config.experiment)
    pid_file.write_text(str(os.getpid()))
    try:
        cfg, runner = make_runner(cfg)
        from sample_factory.algo.runners.runner import AlgoObserver

        observer = type("ProgressObserver", (ProgressReport, AlgoObserver), {})(config.frames)
        runner.register_observer(observer)
        stop_request.attach(runner)
        status = runner.init()
        if status == ExperimentStatus.SUCCESS:
            status = runner.run()
        return int(status)
    finally:
        leftovers = reap_children()
        if leftovers:
            log.info("stopped %d leftover processes", len(leftovers))
        pid_file.unlink(missing_ok=True)


def stop(out: Path, experiment: str = AppoTrainConfig.experiment, timeout: float = 120.0) -> bool:
    """Stop a training started by :func:`train`: SIGINT (final checkpoint), then SIGTERM, then SIGKILL
    of the whole process tree. Returns True if it stopped cleanly."""
    import psutil

    pid_file = pid_file_of(out, experiment)
    if not pid_file.is_file():
        raise FileNotFoundError(f"{pid_file}: no training is running there")
    pid = int(pid_file.read_text())
    try:
        proc = psutil.Process(pid)
        if "workers.appo" not in " ".join(proc.cmdline()) and "corridor" not in " ".join(proc.cmdline()):
            raise ProcessLookupError
    except (psutil.NoSuchProcess, ProcessLookupError):
        pid_file.unlink(missing_ok=True)
        raise FileNotFoundError(f"{pid_file}: process {pid} is not a running corridor training (stale pid file removed)") from None
    def ended() -> bool:  # a zombie has ended too: its parent (maybe not us) has yet to reap it
        try:
            return proc.status() == psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return True

    def wait_for_end(seconds: float) -> bool:
        deadline = time.time() + seconds
        while time.time() < deadline:
            if ended():
                return True
            time.sleep(0.2)
        return ended()

    tree = [proc, *proc.children(recursive=True)]
    clean = False
    for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 15.0)):
        proc.send_signal(sig)
        if wait_for_end(wait):
            clean = sig == signal.SIGINT
            break
        log.warning("training %d did not stop on %s within %.0f s", pid, sig.name, wait)
    for p in tree:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    return clean


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Train the APPO expert (Sample Factory)")
    parser.add_argument("--frames", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--seed", type=int, default=None)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)
    sys.exit(train(AppoTrainConfig(frames=args.frames, out=args.out, resume=args.resume, seed=args.seed)))
