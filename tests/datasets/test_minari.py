"""Interoperability: the export loads with the real minari package; a failed or refused export leaves nothing behind."""

from __future__ import annotations

import json

import gymnasium as gym
import h5py
import numpy as np

from conftest import run_cli, write_synthetic
from datasets import Manifest, TrajectoryDataset
from workers.env import gym_env_spec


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
    assert proc.returncode == 2 and "--dataset-id: invalid Minari dataset id '../evil-v0'" in proc.stderr  # bad input
    assert not list(tmp_path.iterdir())


def _corridor_synthetic(directory, lengths_per_shard):
    """A small synthetic dataset whose manifest says it was made in the environment that export takes."""
    write_synthetic(directory, lengths_per_shard)
    manifest = Manifest.load(directory)
    manifest.env = {"id": gym_env_spec()["id"]}
    manifest.save(directory)
    return directory


def _break_an_obs_chunk(shard):
    """Damage a compressed frame chunk in place: same size, the episode table untouched."""
    with h5py.File(shard, "r") as f:
        info = f["steps/obs"].id.get_chunk_info(0)
    with open(shard, "r+b") as f:
        f.seek(info.byte_offset)  # the zstd frame's magic number: the filter must fail
        f.write(bytes(range(min(16, info.size))))


def test_a_failed_export_leaves_nothing_so_a_rerun_meets_the_same_error(tmp_path):
    data = _corridor_synthetic(tmp_path / "d", [[5, 7], [6]])
    bad = data / "shard-000001.h5"
    _break_an_obs_chunk(bad)  # the first shard's two episodes export, the third episode cannot be read
    root = tmp_path / "minari"
    for _ in range(2):
        proc = run_cli("dataset", "export", data, "--out", root, "--dataset-id", "corridor/x-v0", "--no-verify-checksums",
                       check=False)
        assert proc.returncode == 1 and f"{bad}: cannot read /steps/obs" in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr and "already exists" not in proc.stderr
        assert not root.exists()  # no main_data.hdf5 without metadata.json, nor the folders made for it


def test_export_bad_input_is_one_line_and_exit_2(tmp_path):
    data = _corridor_synthetic(tmp_path / "d", [[5, 7]])
    root = tmp_path / "minari"

    def export(*args):
        proc = run_cli("dataset", "export", *args, check=False)
        assert "Traceback" not in proc.stderr and (proc.returncode == 0 or len(proc.stderr.strip().splitlines()) == 1), proc.stderr
        return proc

    assert export(data, "--out", root, "--dataset-id", "corridor/x-v0").returncode == 0
    assert [p.name for p in (root / "corridor/x-v0").iterdir()] == ["data"]  # the temporary folder was renamed into place
    assert sorted(p.name for p in (root / "corridor/x-v0/data").iterdir()) == ["main_data.hdf5", "metadata.json"]
    again = export(data, "--out", root, "--dataset-id", "corridor/x-v0")
    assert again.returncode == 2 and f"{root / 'corridor/x-v0/data'}: already exists" in again.stderr
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    proc = export(data, "--out", a_file, "--dataset-id", "corridor/x-v0")
    assert proc.returncode == 2 and f"--out {a_file}: is a file" in proc.stderr
    (root / "ns").write_text("")  # a file where the id's namespace folder is to be
    proc = export(data, "--out", root, "--dataset-id", "ns/x-v0")
    assert proc.returncode == 2 and f"--out {root}: cannot write the export there (Not a directory" in proc.stderr
    assert (root / "ns").is_file()
    other = write_synthetic(tmp_path / "other-env", [[5]])
    proc = export(other, "--out", root, "--dataset-id", "corridor/y-v0")
    assert proc.returncode == 2 and "made in env 'synthetic'" in proc.stderr and not (root / "corridor/y-v0").exists()
