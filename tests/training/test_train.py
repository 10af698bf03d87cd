"""Training and playing Decision Transformers, through the real CLI on real expert data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import run_cli
from datasets import ContextWindowSampler, TrajectoryDataset
from training.config import preset_config
from training.train import action_accuracy, load_model, run
from workers.appo_policy import ActionMixing
from workers.policies import PolicyRegistry
from workers.rollout import RolloutConfig
from workers.rollout import run as rollout


@pytest.fixture(scope="module")
def expert_data(tmp_path_factory, policy_registry):
    """Train and held-out datasets played greedily by the exported (random-weight) expert."""
    root = tmp_path_factory.mktemp("expert")
    reg = PolicyRegistry(policy_registry)
    for name, seed, steps in (("train", 1, 3000), ("heldout", 2, 800)):
        rollout(RolloutConfig(out=root / name, steps=steps, policy="tiny-expert", workers=0, envs_per_worker=4, seed=seed,
                              mixing=ActionMixing(greedy=True)), registry=reg)
    return root


def test_tiny_model_learns_the_expert_beyond_the_majority_class(expert_data, tmp_path):
    config = preset_config("tiny", variant="msat", epochs=3, learning_rate=3e-3)
    with TrajectoryDataset.open(expert_data / "train") as ds:
        metrics = run(config, ds, tmp_path / "run", progress=False)
    model, _ = load_model(tmp_path / "run" / "model.pt")
    with TrajectoryDataset.open(expert_data / "heldout") as held:
        sampler = ContextWindowSampler(held, config.model.context_len, 32, seed=0, in_memory=True)
        result = action_accuracy(model, sampler, batches=8, device=torch.device("cpu"))
    acc, majority = np.mean(result["accuracy"]), np.mean(result["majority"])
    assert metrics["loss"] < 3.0
    assert acc > majority + 0.08, (result, metrics)


def test_resume_refuses_another_config_and_continues_the_same(expert_data, tmp_path):
    out = tmp_path / "run"
    base = ["train", "--data", expert_data / "heldout", "--out", out, "--preset", "tiny", "--variant", "mat", "--max-timesteps", 400, "--eval-episodes", 0]
    run_cli(*base)
    first = json.loads((out / "metrics.json").read_text())["step"]
    proc = run_cli(*base, check=False)
    assert proc.returncode == 2 and "pass --resume" in proc.stderr
    proc = run_cli(*base, "--resume", "--batch-size", 8, check=False)
    assert proc.returncode == 2 and "different config" in proc.stderr and "batch_size" in proc.stderr
    run_cli(*base, "--resume", "--epochs", 2, check=False)  # epochs differ too: refused
    saved = torch.load(out / "model.pt", weights_only=True)
    assert saved["state"]["step"] == first


def test_bad_training_names_are_refused(expert_data, tmp_path):
    proc = run_cli("train", "--data", expert_data / "heldout", "--out", tmp_path / "x", "--variant", "gato", "--preset", "tiny", check=False)
    assert proc.returncode == 2 and "unknown variant 'gato'; choose one of baseline, mat, msat" in proc.stderr
    proc = run_cli("train", "--data", tmp_path / "nowhere", "--out", tmp_path / "y", "--preset", "tiny", check=False)
    assert proc.returncode == 1 and "manifest" in proc.stderr


def test_eval_plays_a_trained_model_the_expert_and_random(expert_data, tmp_path, policy_registry):
    out = tmp_path / "run"
    trained = run_cli("train", "--data", expert_data / "heldout", "--out", out, "--preset", "tiny", "--variant", "msat",
                      "--max-timesteps", 400, "--eval-episodes", 2, "--eval-envs", 2)
    assert "epoch 1: return" in trained.stdout  # the per-epoch evaluation played the live model
    result = json.loads(run_cli("eval", "--model", out, "--episodes", 3, "--envs", 3, "--target-rtg", "auto").stdout)
    with TrajectoryDataset.open(expert_data / "heldout") as ds:
        assert result["target_rtg"] == pytest.approx(ds.episode_returns.max())
    assert result["episodes"] == 3 == len(result["returns"]) == len(result["seeds"])
    assert result["variant"] == "msat" and result["return_mean"] == pytest.approx(np.mean(result["returns"]))
    expert = json.loads(run_cli("eval", "--model", "tiny-expert", "--episodes", 2, "--registry", policy_registry).stdout)
    floor = json.loads(run_cli("eval", "--model", "random", "--episodes", 2).stdout)
    assert expert["policy_id"] == "tiny-expert" and floor["policy_id"] == "random"
    assert expert["seeds"] == floor["seeds"], "every policy is judged on the same episodes"
    one = json.loads(run_cli("eval", "--model", "tiny-expert", "--greedy", "--episodes", 4, "--envs", 2, "--registry", policy_registry).stdout)
    two = json.loads(run_cli("eval", "--model", "tiny-expert", "--greedy", "--episodes", 4, "--envs", 2, "--workers", 2,
                             "--registry", policy_registry).stdout)
    assert one["seeds"] == two["seeds"] and one["returns"] == pytest.approx(two["returns"]), "parallel = sequential when greedy"
    proc = run_cli("eval", "--model", "nonexistent", "--episodes", 2, check=False)
    assert proc.returncode == 2 and "unknown policy 'nonexistent'" in proc.stderr
