"""Shared fixtures: real ViZDoom episodes written into real HDF5 datasets in temporary folders."""

from __future__ import annotations

import os

# `make test` runs the suite in TEST_WORKERS pytest-xdist processes (one test file each at a time). Each
# takes its own share of the cores, before torch is imported, so its torch (one OpenMP thread per core
# it has) and the processes it starts (servers, trainings, Ray nodes inherit it) never run two threads
# on one core: two 2-thread torch jobs on 2 cores run 10-20x slower. Measured on 2 cores: the suite in one
# process 740 s; in two unpinned 623 s; in two pinned 488 s.
_WORKER, _WORKERS = os.environ.get("PYTEST_XDIST_WORKER", ""), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_MACHINE_CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
if _WORKER.startswith("gw") and hasattr(os, "sched_setaffinity") and 1 < _WORKERS <= len(os.sched_getaffinity(0)):
    os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[int(_WORKER[2:]) % _WORKERS::_WORKERS])

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
CORRIDOR = [str(Path(sys.executable).with_name("corridor"))]


def run_cli(*args: str, check: bool = True, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """The real CLI in a subprocess, as a user runs it."""
    proc = subprocess.run([*CORRIDOR, *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=REPO, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"corridor {' '.join(map(str, args))} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def machine_cpus() -> list[int]:
    """The CPUs the test run may use, as before this worker was pinned to its share of them."""
    return list(_MACHINE_CPUS)


@pytest.fixture(scope="session")
def random_dataset(tmp_path_factory) -> Path:
    """~900 steps of random-policy Deadly Corridor in 3 shards, written by the real rollout."""
    from workers.rollout import RolloutConfig, roll_out

    out = tmp_path_factory.mktemp("data") / "random"
    roll_out(RolloutConfig(out=out, steps=900, seed=7, shard_steps=300, workers=0, envs_per_worker=2))
    return out


def sample_factory_actor_critic():
    """Sample Factory's own actor-critic for doom_deadly_corridor, randomly initialised, with
    non-trivial observation statistics (as after training)."""
    import gymnasium as gym
    import torch
    from sample_factory.model.actor_critic import create_actor_critic
    from sf_examples.vizdoom.train_vizdoom import parse_vizdoom_cfg, register_vizdoom_components

    register_vizdoom_components()
    cfg = parse_vizdoom_cfg(argv=["--env=doom_deadly_corridor", "--experiment=corridor_test", "--device=cpu"])
    obs_space = gym.spaces.Dict({"obs": gym.spaces.Box(0, 255, (3, 72, 128), np.uint8)})
    action_space = gym.spaces.Tuple([gym.spaces.Discrete(n) for n in (3, 3, 3, 2)])
    torch.manual_seed(0)
    model = create_actor_critic(cfg, obs_space, action_space)
    rms = model.obs_normalizer.running_mean_std.running_mean_std["obs"]
    g = torch.Generator().manual_seed(0)
    rms.running_mean.copy_(torch.rand(rms.running_mean.shape, generator=g, dtype=torch.float64) * 0.5)
    rms.running_var.copy_(torch.rand(rms.running_var.shape, generator=g, dtype=torch.float64) * 0.1 + 0.01)
    model.eval()
    return cfg, model


@pytest.fixture(scope="session")
def policy_registry(tmp_path_factory) -> Path:
    """A registry holding 'tiny-expert', exported by the real `corridor appo export` from a
    Sample Factory checkpoint laid out as Sample Factory writes it (random weights)."""
    import json

    import torch

    cfg, model = sample_factory_actor_critic()
    root = tmp_path_factory.mktemp("appo")
    exp = root / "train_dir" / "corridor_test"
    (exp / "checkpoint_p0").mkdir(parents=True)
    (exp / "config.json").write_text(json.dumps(vars(cfg), default=str))
    ckpt = exp / "checkpoint_p0" / "checkpoint_000000007_1234.pth"
    torch.save({"train_step": 7, "env_steps": 1234, "best_performance": 0.0, "model": model.state_dict(),
                "optimizer": {}, "curr_lr": 1e-4}, ckpt)
    registry = root / "registry"
    run_cli("appo", "export", ckpt, "--name", "tiny-expert", "--episodes", 3, "--envs", 3, "--registry", registry)
    return registry


@pytest.fixture(scope="session")
def expert_data(tmp_path_factory, policy_registry) -> Path:
    """Train (3,000 steps) and held-out (800) datasets played greedily by the exported
    (random-weight) 'tiny-expert', for the learning tests: a deterministic policy to imitate."""
    from workers.policy_knobs import ActionMixing
    from workers.policy_registry import PolicyRegistry
    from workers.rollout import RolloutConfig, roll_out

    root = tmp_path_factory.mktemp("expert")
    reg = PolicyRegistry(policy_registry)
    for name, seed, steps in (("train", 1, 3000), ("heldout", 2, 800)):
        roll_out(RolloutConfig(out=root / name, steps=steps, policy="tiny-expert", workers=0, envs_per_worker=4, seed=seed,
                               mixing=ActionMixing(greedy=True)), registry=reg)
    return root


@pytest.fixture()
def dataset_copy(random_dataset, tmp_path) -> Path:
    """A private copy to damage."""
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(random_dataset, dst)
    return dst


def synthetic_episode(length: int, seed: int, rewards=None):
    """An EpisodeBuffer of given length with distinct frames (frame t is filled with t % 251)."""
    from datasets import EpisodeBuffer

    rng = np.random.default_rng(seed)
    ep = EpisodeBuffer(seed=seed, policy_id="synthetic")
    rewards = rng.normal(0, 0.1, size=length) if rewards is None else rewards
    for t in range(length):
        obs = np.full((3, 72, 128), t % 251, np.uint8)
        nxt = np.zeros((3, 72, 128), np.uint8)
        ep.add(obs, rng.integers(0, (3, 3, 3, 2)), rewards[t], nxt, t == length - 1, False)
    return ep


def write_synthetic(directory: Path, lengths_per_shard: list[list[int]], codec: str = "zstd") -> Path:
    from datasets import DatasetWriter

    writer = DatasetWriter.create(directory, env={"id": "synthetic"}, policy={"id": "synthetic"}, seeds={}, codec=codec)
    k = 0
    for slot, lengths in enumerate(lengths_per_shard):
        w = writer.shard_writer(slot)
        for n in lengths:
            w.add_episode(synthetic_episode(n, seed=k))
            k += 1
        writer.commit(w.close())
    return directory


@pytest.fixture(scope="session", autouse=True)
def _fixed_hash_seed():
    """The processes the tests start (the CLI, servers) hash strings the same way in every run; the
    environment is as it was once the session ends. Session-scoped, so module-scoped servers get it too."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PYTHONHASHSEED", os.environ.get("PYTHONHASHSEED", "0"))
        yield


def _in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """In CI (``CI`` set, as `.ci/run` runs), a test that needs the ``browser`` fixture and skips
    fails instead: `.ci/run` installs Chromium, so a skip there means the dashboard went untested."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and _in_ci() and "browser" in getattr(item, "fixturenames", ()):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"a browser test may not skip in CI (CI={os.environ['CI']!r}): {reason}"
