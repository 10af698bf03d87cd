"""Interoperability: the export loads with the real minari package."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np

from conftest import run_cli
from datasets import TrajectoryDataset


def test_export_loads_with_minari(random_dataset, tmp_path, monkeypatch):
    root = tmp_path / "minari"
    run_cli("dataset", "export", random_dataset, "--format", "minari", "--out", root,
            "--dataset-id", "corridor/deadly-corridor-random-v0")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    import minari

    md = minari.load_dataset("corridor/deadly-corridor-random-v0")
    assert md.observation_space == gym.spaces.Box(0, 255, (3, 72, 128), np.uint8)
    assert md.action_space == gym.spaces.Tuple([gym.spaces.Discrete(n) for n in (3, 3, 3, 2)])
    with TrajectoryDataset.open(random_dataset) as ds:
        assert md.total_episodes == ds.num_episodes and md.total_steps == ds.num_steps
        for ours, theirs in zip(ds.iter_episodes(), md.iterate_episodes()):
            assert theirs.observations.shape == (len(ours) + 1, 3, 72, 128)
            assert np.array_equal(theirs.observations[:-1], ours.obs)
            assert np.array_equal(np.stack(theirs.actions, axis=1), ours.actions)
            assert np.allclose(theirs.rewards, ours.rewards)
            assert np.array_equal(theirs.terminations, ours.terminated)
            assert np.array_equal(theirs.truncations, ours.truncated)
    # the env_spec travels with the data: Minari rebuilds the very environment that made it
    env = md.recover_environment()
    try:
        assert env.spec.id == "corridor/DeadlyCorridor-v0"
        assert env.unwrapped.spec.entry_point == "workers.env:DeadlyCorridorEnv"
        with TrajectoryDataset.open(random_dataset) as ds:
            first = ds.episode(0)
        obs, _ = env.reset(seed=first.seed)
        assert np.array_equal(obs, first.obs[0])  # same engine seed, same first frame
        assert env.action_space == md.action_space
    finally:
        env.close()
    metadata = json.loads((root / "corridor/deadly-corridor-random-v0/data/metadata.json").read_text())
    assert str(random_dataset.parent) not in json.dumps(metadata)  # no path of this machine


def test_export_refuses_path_like_ids(random_dataset, tmp_path):
    proc = run_cli("dataset", "export", random_dataset, "--out", tmp_path, "--dataset-id", "../evil-v0", check=False)
    assert proc.returncode == 1 and "invalid Minari dataset id '../evil-v0'" in proc.stderr
