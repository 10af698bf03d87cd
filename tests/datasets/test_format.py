"""The dataset format: round trips, manifest, verify, and every kind of bad input."""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import shutil
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import run_cli, synthetic_episode, write_synthetic
from datasets import (FORMAT_VERSION, DatasetError, DatasetExists, DatasetWriter, Manifest, ManifestError, ShardError,
                      TrajectoryDataset, verify_dataset)
from datasets.writer import ShardWriter, sha256_of, shard_file_name
from workers.episodes import RandomBatchedPolicy, record_episodes


def _hashes(directory):
    return {p.name: sha256_of(p) for p in sorted(directory.iterdir()) if p.is_file()}


@pytest.mark.parametrize("codec", ["zstd", "lz4", "gzip", "none"])
def test_real_episodes_round_trip_with_every_codec(tmp_path, codec):
    episodes = record_episodes(2, RandomBatchedPolicy(0), seed=100, num_envs=2)
    writer = DatasetWriter.create(tmp_path / codec, env={"id": "x"}, policy={"id": "random"}, seeds={}, codec=codec)
    w = writer.shard_writer(0)
    ids = [w.add_episode(ep) for ep in episodes]
    writer.commit(w.close())
    with TrajectoryDataset.open(tmp_path / codec) as ds:
        assert ds.num_episodes == 2 and ds.num_steps == sum(len(e) for e in episodes)
        assert ds.episode_ids.tolist() == ids
        for src, got in zip(episodes, ds.iter_episodes()):
            assert np.array_equal(got.obs, np.stack(src.obs))
            assert np.array_equal(got.actions, np.stack(src.actions))
            assert np.allclose(got.rewards, src.rewards)
            assert got.terminated[-1] == src.terminated and got.truncated[-1] == src.truncated
            assert not got.terminated[:-1].any() and not got.truncated[:-1].any()
            assert np.array_equal(got.final_obs, src.final_obs)
            assert got.seed == src.seed and got.policy_id == "random"
            assert got.episode_return == pytest.approx(src.episode_return, abs=1e-5)
        h5 = ds.shards[0].h5["steps/obs"]
        assert h5.chunks == (16, 3, 72, 128)
        assert (h5._filters != {}) == (codec != "none")


# A shard's sha256 as the writer made it before frames were written chunk by chunk (83f3b15): a dataset
# regenerated from its recipe must keep the manifest hash that its committed results record.
SHARD_SHA256_OF_WHOLE_EPISODE_WRITES = {
    "zstd": "c50db17f29fa95b072332e0821c98c84dc5d47cd668d7c0d45f5a7a9971c94c4",
    "gzip": "1dbec714c0340dd14f99ee2c3353925e679838be1413622d8f14b4b0deb7c042",
    "none": "7ee0780701bfe14dfa33035f7f34cad28fd27b803b0c737864ae66253f06ccd9",
}


@pytest.mark.parametrize("codec", sorted(SHARD_SHA256_OF_WHOLE_EPISODE_WRITES))
def test_shard_bytes_are_those_of_whole_episode_writes(tmp_path, codec):
    writer = ShardWriter(tmp_path, 0, codec)
    for k, n in enumerate([1, 15, 16, 17, 40, 3]):  # episodes that start and end inside chunks (16 frames) and on their edges
        writer.add_episode(synthetic_episode(n, seed=k))
    assert writer.close().sha256 == SHARD_SHA256_OF_WHOLE_EPISODE_WRITES[codec]


def test_writing_an_episode_holds_no_stacked_copy_of_its_frames(tmp_path):
    writer = ShardWriter(tmp_path, 0, "zstd")
    writer.add_episode(synthetic_episode(5, seed=0))  # the next episode starts inside a chunk
    episode = synthetic_episode(300, seed=1)  # 300 frames: 7.9 MB
    tracemalloc.start()
    try:
        writer.add_episode(episode)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    writer.close()
    assert peak < 1.5 * 2**20, f"{peak / 2**20:.1f} MB allocated while writing (one chunk of 16 frames is 0.42 MB)"


def test_manifest_records_provenance_and_shards(random_dataset):
    manifest = json.loads((random_dataset / "manifest.json").read_text())
    assert manifest["format_version"] == 1
    assert manifest["env"]["id"] == "corridor/DeadlyCorridor-v0"
    assert set(manifest["env"]["versions"]) >= {"vizdoom", "sample-factory", "corridor"}
    assert manifest["policy"]["id"] == "random" and manifest["seeds"]["job_seed"] == 7
    assert manifest["codec"] == {"name": "zstd", "level": 3}
    assert len(manifest["shards"]) >= 3
    for s in manifest["shards"]:
        path = random_dataset / s["file"]
        assert sha256_of(path) == s["sha256"] and path.stat().st_size == s["bytes"]
    with TrajectoryDataset.open(random_dataset) as ds:
        assert ds.num_steps == sum(s["steps"] for s in manifest["shards"]) >= 900
        assert len(set(ds.episode_ids.tolist())) == ds.num_episodes
        assert np.allclose(np.add.reduceat(ds.rewards.astype(np.float64), ds.episode_starts), ds.episode_returns, atol=1e-5)


def test_verify_passes_on_a_fresh_dataset(random_dataset):
    report = verify_dataset(random_dataset)
    assert report.ok, report.problems
    proc = run_cli("dataset", "verify", random_dataset)
    assert proc.stdout.startswith("OK:")


def test_info_prints_statistics(random_dataset):
    summary = json.loads(run_cli("dataset", "info", random_dataset, "--json").stdout)
    with TrajectoryDataset.open(random_dataset) as ds:
        assert summary["episodes"] == ds.num_episodes and summary["steps"] == ds.num_steps
        assert summary["return"]["mean"] == pytest.approx(ds.episode_returns.mean())
        assert summary["return"]["p50"] == pytest.approx(np.median(ds.episode_returns))
    assert summary["compression_ratio"] > 1.2  # zstd on real frames
    assert summary["bytes_on_disk"] == sum(p.stat().st_size for p in random_dataset.glob("shard-*.h5"))
    text = run_cli("dataset", "info", random_dataset).stdout
    assert "return" in text and "ratio" in text and "random" in text


def _shard(directory, i):
    return sorted(directory.glob("shard-*.h5"))[i]


def test_truncated_shard(dataset_copy):
    bad = _shard(dataset_copy, 1)
    with open(bad, "r+b") as f:
        f.truncate(bad.stat().st_size // 2)
    with pytest.raises(ShardError, match=bad.name) as exc:
        TrajectoryDataset.open(dataset_copy)
    assert "truncated" in str(exc.value)
    with TrajectoryDataset.open(dataset_copy, strict=False) as ds:  # the others stay readable
        assert len(ds.shards) == 2 and len(ds.skipped) == 1
        assert ds.episode(0).obs.shape[1:] == (3, 72, 128)
    proc = run_cli("dataset", "verify", dataset_copy, check=False)
    assert proc.returncode == 1 and bad.name in proc.stderr and "truncated" in proc.stderr


def test_tampered_shard_is_caught_by_checksum(dataset_copy):
    bad = _shard(dataset_copy, 0)
    with h5py.File(bad, "r+") as f:  # same size, different content
        f["steps/reward"][0] += 1.0
    proc = run_cli("dataset", "verify", dataset_copy, check=False)
    assert proc.returncode == 1
    assert f"{bad.name}: checksum mismatch" in proc.stderr
    assert "stored return differs" in proc.stderr
    assert _shard(dataset_copy, 1).name not in proc.stderr


def test_missing_shard(dataset_copy):
    gone = _shard(dataset_copy, 2)
    gone.unlink()
    with pytest.raises(ShardError, match=f"{gone.name}: missing"):
        TrajectoryDataset.open(dataset_copy)
    report = verify_dataset(dataset_copy)
    assert [p[0].endswith(gone.name) for p in report.problems] == [True]


def test_unknown_manifest_version(dataset_copy):
    path = dataset_copy / "manifest.json"
    obj = json.loads(path.read_text())
    obj["format_version"] = 99
    path.write_text(json.dumps(obj))
    with pytest.raises(ManifestError, match="unknown format version 99.*versions \\[1\\]") as exc:
        TrajectoryDataset.open(dataset_copy)
    assert exc.value.path == path
    assert run_cli("dataset", "verify", dataset_copy, check=False).returncode == 1


def test_shard_listed_twice(dataset_copy):
    path = dataset_copy / "manifest.json"
    obj = json.loads(path.read_text())
    obj["shards"].append(obj["shards"][0])
    path.write_text(json.dumps(obj))
    with pytest.raises(ManifestError, match=f"shard {obj['shards'][0]['file']} is listed twice"):
        TrajectoryDataset.open(dataset_copy)


def test_shard_name_that_is_a_path_is_refused(dataset_copy):
    path = dataset_copy / "manifest.json"
    obj = json.loads(path.read_text())
    obj["shards"][0]["file"] = "../../etc/passwd"
    path.write_text(json.dumps(obj))
    with pytest.raises(ManifestError, match="invalid shard file name"):
        TrajectoryDataset.open(dataset_copy)


def test_leftover_temporary_file_is_ignored_by_readers_and_named_by_verify(dataset_copy):
    from datasets import ShardWriter

    crashed = ShardWriter(dataset_copy, slot=42)
    crashed.add_episode(synthetic_episode(5, seed=1))
    crashed._h5.flush()  # a writer killed here leaves its temporary file behind
    with TrajectoryDataset.open(dataset_copy) as ds:
        assert len(ds.shards) == 3
    report = verify_dataset(dataset_copy)
    assert report.ok and report.problems == []  # not part of the dataset: named, not failed
    assert len(report.notes) == 1
    assert report.notes[0][0].endswith(".shard-000042.h5.tmp") and "leftover temporary file" in report.notes[0][1]
    crashed.abort()
    assert verify_dataset(dataset_copy).notes == []


def test_readers_never_modify_data(dataset_copy):
    before = _hashes(dataset_copy)
    with TrajectoryDataset.open(dataset_copy) as ds:
        ds.load_into_memory()
        list(ds.iter_episodes())
        ds.summary()
    verify_dataset(dataset_copy)
    run_cli("dataset", "info", dataset_copy)
    assert _hashes(dataset_copy) == before


def test_writer_refuses_unfinished_episode_and_existing_dataset(tmp_path):
    write_synthetic(tmp_path / "d", [[5]])
    with pytest.raises(DatasetError, match="a dataset already exists"):
        DatasetWriter.create(tmp_path / "d", env={}, policy={}, seeds={})
    (tmp_path / "a-file").write_text("")
    run = tmp_path / "run"  # a training run's directory: a dataset written there would sit beside its checkpoint
    run.mkdir()
    (run / "model.pt").write_bytes(b"a checkpoint")
    # a bad --out (DatasetExists: the CLI's rc 2), not a dataset that cannot be read (rc 1); before any work
    for out, expected in ((tmp_path / "a-file", f"{tmp_path / 'a-file'}: a file, not a directory"),
                          (run, f"{run}: a training run (it holds model.pt), not a dataset")):
        with pytest.raises(DatasetExists, match=re.escape(expected)):
            DatasetWriter.create(out, env={}, policy={}, seeds={})
    assert [p.name for p in run.iterdir()] == ["model.pt"] and (tmp_path / "a-file").read_text() == ""
    from datasets import EpisodeBuffer, ShardWriter

    ep = EpisodeBuffer(seed=0, policy_id="p")
    ep.add(np.zeros((3, 72, 128), np.uint8), (0, 0, 0, 0), 0.0, None, False, False)
    w = ShardWriter(tmp_path / "d", slot=1)
    with pytest.raises(DatasetError, match="unfinished episode"):
        w.add_episode(ep)
    bad = synthetic_episode(20, seed=0)
    bad.obs[7] = np.zeros((3, 64, 64), np.uint8)
    with pytest.raises(DatasetError, match=r"observation 7 of the episode has shape \(3, 64, 64\), expected \(3, 72, 128\)"):
        w.add_episode(bad)
    w.abort()
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "d").iterdir())
    with pytest.raises(ValueError, match="unknown codec 'brotli'; choose one of zstd, lz4, gzip, none"):
        DatasetWriter.create(tmp_path / "e", env={}, policy={}, seeds={}, codec="brotli")


def test_episode_ids_unique_across_concurrent_writers(tmp_path):
    """Two writers (as two rollout actors would) write slots side by side; the coordinator commits both."""
    writer = DatasetWriter.create(tmp_path / "d", env={}, policy={"id": "p"}, seeds={})
    a, b = writer.shard_writer(0), writer.shard_writer(1)
    for k in range(3):
        a.add_episode(synthetic_episode(4, seed=k))
        b.add_episode(synthetic_episode(6, seed=10 + k))
    for w in (b, a):
        writer.commit(w.close())
    with TrajectoryDataset.open(tmp_path / "d") as ds:
        assert ds.num_episodes == 6 and len(set(ds.episode_ids.tolist())) == 6
    assert verify_dataset(tmp_path / "d").ok


def test_recover_commits_closed_shards_and_drops_open_ones(tmp_path):
    """A coordinator crash between a writer's rename and the manifest commit: recovery adopts the
    closed shard (whole episodes, real checksum), deletes the half-written one, keeps the rest."""
    from datasets import DatasetWriter, ShardWriter

    directory = write_synthetic(tmp_path / "d", [[5, 7]])
    committed = (directory / "shard-000000.h5").read_bytes()
    closed = ShardWriter(directory, slot=1)
    for k in range(3):
        closed.add_episode(synthetic_episode(4 + k, seed=100 + k))
    closed.close()  # renamed into place, never committed
    open_ = ShardWriter(directory, slot=2)
    open_.add_episode(synthetic_episode(6, seed=200))
    open_._h5.flush()
    open_._lock.close()  # its process died mid-shard: the writers lock went with it, the temporary file stayed
    report = verify_dataset(directory)  # files beside the dataset are named, the dataset itself is sound
    assert report.ok and sorted(Path(f).name for f, _ in report.notes) == [".shard-000002.h5.tmp", "shard-000001.h5"]
    _, adopted = DatasetWriter.recover(directory)
    assert [(a.file, a.steps, a.episodes) for a in adopted] == [("shard-000001.h5", 15, 3)]
    assert verify_dataset(directory).ok and (directory / "shard-000000.h5").read_bytes() == committed
    with TrajectoryDataset.open(directory) as ds:
        assert ds.num_steps == 12 + 15 and len(ds.episode_lengths) == 5
    _, again = DatasetWriter.recover(directory)
    assert again == []


def _write_a_shard_slowly(directory, ready, release) -> None:
    from datasets import ShardWriter

    writer = ShardWriter(directory, slot=1)
    writer.add_episode(synthetic_episode(5, seed=300))
    ready.set()
    release.wait(30)
    writer.add_episode(synthetic_episode(3, seed=301))
    writer.close()


def test_recovery_waits_for_a_writer_that_outlived_its_coordinator(tmp_path):
    """A crashed server's rollout actor can go on writing for a few seconds (seen in the restart
    test: a shard written after recovery had run, left half-written). Recovery waits for every live
    writer (the writers lock), names the lock when one is still running at its deadline, and then
    adopts what that writer closed, leaving no temporary file."""
    import multiprocessing as mp
    import threading

    from datasets import DatasetWriter

    directory = write_synthetic(tmp_path / "d", [[5, 7]])
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    orphan = ctx.Process(target=_write_a_shard_slowly, args=(directory, ready, release))
    orphan.start()
    try:
        assert ready.wait(30)
        with pytest.raises(DatasetError, match=r"still running after 0.2 s \(it holds \.writers\.lock\)"):
            DatasetWriter.recover(directory, wait_s=0.2)
        assert (directory / ".shard-000001.h5.tmp").exists()  # the refused recovery touched nothing
        threading.Timer(0.5, release.set).start()
        _, adopted = DatasetWriter.recover(directory, wait_s=30)
    finally:
        release.set()
        orphan.join(30)
    assert [(a.file, a.steps, a.episodes) for a in adopted] == [("shard-000001.h5", 8, 2)]
    assert verify_dataset(directory).ok and not list(directory.glob(".*.tmp"))


def test_dataset_errors_survive_pickling():
    """Ray and process pools pickle exceptions: the caller must get the same error back, naming its file."""
    import pickle

    from datasets import ManifestError, ShardError

    for cls in (ManifestError, ShardError):
        err = pickle.loads(pickle.dumps(cls("/data/x/shard-000001.h5", "truncated")))
        assert type(err) is cls and str(err) == "/data/x/shard-000001.h5: truncated" and err.reason == "truncated"


def _overwrite_inside_an_obs_chunk(shard):
    """Damage compressed frame data in place: same size, the episode table untouched."""
    with h5py.File(shard, "r") as f:
        info = f["steps/obs"].id.get_chunk_info(0)
    with open(shard, "r+b") as f:
        f.seek(info.byte_offset)  # the compressed frame's header: the filter must fail
        f.write(bytes(range(64)))


def test_a_shard_damaged_in_place_is_a_shard_error_naming_it_and_the_dataset(dataset_copy):
    bad = _shard(dataset_copy, 0)
    size = bad.stat().st_size
    _overwrite_inside_an_obs_chunk(bad)
    assert bad.stat().st_size == size
    with TrajectoryDataset.open(dataset_copy) as ds:  # size and episode table still match: opening passes
        assert ds.summary()["episodes"] > 0
        with pytest.raises(ShardError, match=rf"{bad.name}: cannot read /steps/obs rows 0\.\.") as exc:
            ds.load_into_memory()
        assert str(dataset_copy) in str(exc.value) and "corridor dataset verify" in str(exc.value)
        with pytest.raises(ShardError, match=bad.name):
            ds.episode(0)
    with pytest.raises(ShardError, match=f"{bad.name}: checksum mismatch"):  # what train does on open
        TrajectoryDataset.open(dataset_copy, verify_checksums=True)
    proc = run_cli("train", "--data", dataset_copy, "--out", dataset_copy.parent / "run", "--preset", "tiny", check=False)
    assert proc.returncode == 1 and f"{bad.name}: checksum mismatch" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    proc = run_cli("train", "--data", dataset_copy, "--out", dataset_copy.parent / "run2", "--preset", "tiny",
                   "--no-verify-checksums", check=False)
    assert proc.returncode == 1 and f"{bad.name}: cannot read /steps/obs" in proc.stderr, proc.stderr
    proc = run_cli("dataset", "export", dataset_copy, "--out", dataset_copy.parent / "minari", "--dataset-id", "corridor/x-v0",
                   check=False)  # an export, too, is of the data the manifest vouches for
    assert proc.returncode == 1 and f"{bad.name}: checksum mismatch" in proc.stderr, proc.stderr
    assert not (dataset_copy.parent / "minari").exists()
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("shards", [None, 3, "shard-000000.h5", [1]])
def test_a_manifest_with_malformed_shards_is_a_manifest_error_and_one_cli_line(dataset_copy, shards):
    path = dataset_copy / "manifest.json"
    obj = json.loads(path.read_text())
    obj["shards"] = shards
    path.write_text(json.dumps(obj))
    with pytest.raises(ManifestError, match="malformed") as exc:
        TrajectoryDataset.open(dataset_copy)
    assert exc.value.path == path
    for command in (["dataset", "verify", dataset_copy], ["dataset", "info", dataset_copy],
                    ["train", "--data", dataset_copy, "--out", dataset_copy.parent / "r", "--preset", "tiny"]):
        proc = run_cli(*command, check=False)
        assert proc.returncode == 1, (command, proc.stderr)
        assert "Traceback" not in proc.stderr and "manifest.json: malformed" in proc.stderr, (command, proc.stderr)


def _relist(directory):
    """Make the manifest vouch for the shard files as they are now (bytes, sha256): damage that only
    the shard's own check can see."""
    manifest = Manifest.load(directory)
    manifest.shards = [dataclasses.replace(e, bytes=(directory / e.file).stat().st_size, sha256=sha256_of(directory / e.file))
                       for e in manifest.shards]
    manifest.save(directory)


def _rewrite_episode_column(shard, name, edit):
    with h5py.File(shard, "r+") as f:
        values = edit(f[f"episodes/{name}"][()])
        del f[f"episodes/{name}"]
        f["episodes"].create_dataset(name, data=values)


# shard 0 holds episodes 0, 1, 2 of 5, 7 and 4 steps: starts 0, 5, 12; 16 steps
EPISODE_TABLE_DAMAGE = {
    "a start row missing": ("start", lambda s: s[:-1], "episode table: /episodes/start has 2 rows, /episodes/id 3"),
    "a start shifted": ("start", lambda s: s + np.array([0, 1, 0]), "episode table: episode 1 starts at step 6, the lengths before it say 5"),
    "a length short": ("length", lambda n: n - np.array([0, 0, 1]), "episode table: the episodes cover 15 steps, the shard holds 16"),
    "an empty episode": ("length", lambda n: n * np.array([1, 0, 1]), "episode table: episode 1 has length 0"),
}


@pytest.mark.parametrize("damage", sorted(EPISODE_TABLE_DAMAGE))
def test_an_episode_table_that_does_not_tile_the_steps_is_a_shard_error_naming_the_shard(tmp_path, damage):
    column, edit, reason = EPISODE_TABLE_DAMAGE[damage]
    directory = write_synthetic(tmp_path / "d", [[5, 7, 4], [6]])
    bad = directory / "shard-000000.h5"
    _rewrite_episode_column(bad, column, edit)
    _relist(directory)
    with pytest.raises(ShardError) as exc:
        TrajectoryDataset.open(directory)
    assert exc.value.path == bad and exc.value.reason == reason
    with TrajectoryDataset.open(directory, strict=False) as ds:  # the other shard stays readable
        assert ds.num_steps == 6 and [str(e) for e in ds.skipped] == [f"{bad}: {reason}"]
    assert verify_dataset(directory).problems == [(str(bad), reason)]  # verify makes the same one check


def test_info_on_a_shard_with_fewer_start_rows_is_a_skipped_shard_not_a_traceback(tmp_path):
    directory = write_synthetic(tmp_path / "d", [[5, 7, 4], [6]])
    bad = directory / "shard-000000.h5"
    _rewrite_episode_column(bad, "start", lambda s: s[:-1])
    _relist(directory)
    proc = run_cli("dataset", "info", directory, check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert f"SKIPPED      {bad}: episode table: /episodes/start has 2 rows, /episodes/id 3" in proc.stdout


@pytest.mark.parametrize("version", [FORMAT_VERSION + 1, 0])
def test_a_shard_of_an_unknown_format_version_is_refused_in_one_line_naming_the_versions(tmp_path, version):
    """The same rule as the manifest's: only the versions this corridor reads (a newer one, or one before the first)."""
    directory = write_synthetic(tmp_path / "d", [[5]])
    shard = directory / "shard-000000.h5"
    with h5py.File(shard, "r") as f:
        assert f.attrs["format_version"] == FORMAT_VERSION
    with h5py.File(shard, "r+") as f:
        f.attrs["format_version"] = version
    _relist(directory)
    with pytest.raises(ShardError) as exc:
        TrajectoryDataset.open(directory)
    assert str(exc.value) == (f"{shard}: format version {version}: this corridor reads versions [{FORMAT_VERSION}] "
                              f"(a newer version needs a newer corridor)")


def _closed_shard(directory, slot, lengths):
    """A shard a writer closed (renamed into place) and no coordinator committed."""
    writer = ShardWriter(directory, slot)
    for k, n in enumerate(lengths):
        writer.add_episode(synthetic_episode(n, seed=100 * slot + k))
    writer.close()
    return directory / shard_file_name(slot)


def test_recovery_adopts_only_sound_new_shards_and_sets_the_others_aside(tmp_path, caplog):
    """A copied shard (episode ids the dataset has) was adopted, and a truncated one made recovery
    raise after earlier adoptions were saved, so every later recovery failed on it. Now each
    candidate passes the reader's shard check and brings new ids, or is set aside, and recovery goes on."""
    directory = write_synthetic(tmp_path / "d", [[5, 7]])
    committed = (directory / "shard-000000.h5").read_bytes()
    _closed_shard(directory, 1, [4, 6])  # sound
    truncated = _closed_shard(directory, 2, [5])
    with open(truncated, "r+b") as f:
        f.truncate(truncated.stat().st_size // 2)
    shutil.copy(directory / "shard-000000.h5", directory / "shard-000003.h5")  # ids 0 and 1 again
    _closed_shard(directory, 4, [3])  # sound, after the bad ones
    _rewrite_episode_column(_closed_shard(directory, 5, [2, 2]), "start", lambda s: s[:-1])  # HDF5 fine, table not
    with caplog.at_level(logging.WARNING, logger="datasets.writer"):
        _, adopted = DatasetWriter.recover(directory)
    assert [(a.file, a.steps, a.episodes) for a in adopted] == [("shard-000001.h5", 10, 2), ("shard-000004.h5", 3, 1)]
    aside = sorted(p.name for p in directory.iterdir() if p.suffix in (".unreadable", ".duplicate"))
    assert aside == ["shard-000002.h5.unreadable", "shard-000003.h5.duplicate", "shard-000005.h5.unreadable"]
    assert not list(directory.glob("shard-00000[235].h5"))
    assert "episode id 0 is already in the dataset" in caplog.text and "/episodes/start has 1 rows" in caplog.text
    assert (directory / "shard-000000.h5").read_bytes() == committed
    report = verify_dataset(directory)
    assert report.ok, report.problems
    assert sorted(Path(f).name for f, _ in report.notes) == aside
    with TrajectoryDataset.open(directory) as ds:
        assert ds.num_steps == 12 + 10 + 3 and len(set(ds.episode_ids.tolist())) == ds.num_episodes == 5
    _, again = DatasetWriter.recover(directory)  # nothing left to meet again
    assert again == [] and len(Manifest.load(directory).shards) == 3
