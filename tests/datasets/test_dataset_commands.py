"""`corridor dataset info | verify | actions` on small damaged, cluttered or empty datasets: what each
prints and its exit code (README: 2 for a bad input, 1 for a dataset missing, damaged or failing
its checksums)."""

from __future__ import annotations

import json

from conftest import run_cli, synthetic_episode, write_synthetic
from datasets import ShardWriter, verify_dataset


def _truncate(shard):
    with open(shard, "r+b") as f:
        f.truncate(shard.stat().st_size // 2)


def test_info_on_a_damaged_dataset_prints_the_summary_and_exits_1(tmp_path):
    directory = write_synthetic(tmp_path / "d", [[5, 7], [6]])
    assert run_cli("dataset", "info", directory, check=False).returncode == 0
    bad = directory / "shard-000001.h5"
    _truncate(bad)
    text = run_cli("dataset", "info", directory, check=False)
    assert text.returncode == 1 and "Traceback" not in text.stderr, text.stderr
    assert "episodes     2    steps 12    shards 1" in text.stdout and f"SKIPPED      {bad}: truncated" in text.stdout
    as_json = run_cli("dataset", "info", directory, "--json", check=False)
    assert as_json.returncode == 1
    summary = json.loads(as_json.stdout)
    assert summary["episodes"] == 2 and len(summary["skipped_shards"]) == 1
    assert summary["skipped_shards"][0].startswith(f"{bad}: truncated or altered")


def test_verify_names_files_beside_a_sound_dataset_as_notes_and_exits_0(tmp_path):
    directory = write_synthetic(tmp_path / "d", [[5, 7]])
    (directory / ".shard-000042.h5.tmp").write_bytes(b"a writer died here")
    unlisted = ShardWriter(directory, slot=3)  # closed, never committed
    unlisted.add_episode(synthetic_episode(4, seed=9))
    unlisted.close()
    report = verify_dataset(directory)
    assert report.ok and report.problems == []
    assert [(f.rsplit("/", 1)[1], what.split(" (")[0]) for f, what in report.notes] == [
        (".shard-000042.h5.tmp", "leftover temporary file from an interrupted writer"),
        ("shard-000003.h5", "shard file not listed in the manifest"),
    ]
    proc = run_cli("dataset", "verify", directory, check=False)
    assert proc.returncode == 0 and proc.stdout.startswith("OK: 1 shards, 2 episodes, 12 steps"), proc.stderr
    assert f"NOTE {directory / '.shard-000042.h5.tmp'}: leftover temporary file" in proc.stderr
    assert f"NOTE {directory / 'shard-000003.h5'}: shard file not listed" in proc.stderr and "BAD" not in proc.stderr
    _truncate(directory / "shard-000000.h5")  # the dataset itself damaged: exit 1, the notes still named
    proc = run_cli("dataset", "verify", directory, check=False)
    assert proc.returncode == 1 and f"BAD {directory / 'shard-000000.h5'}: truncated" in proc.stderr
    assert "NOTE" in proc.stderr


def test_actions_refuses_an_empty_dataset_and_names_the_quantile_flag(tmp_path):
    empty = write_synthetic(tmp_path / "empty", [])
    proc = run_cli("dataset", "actions", empty, check=False)
    assert proc.returncode == 2 and f"{empty}: the dataset holds no episodes" in proc.stderr, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and not proc.stdout
    directory = write_synthetic(tmp_path / "d", [[5, 7]])
    proc = run_cli("dataset", "actions", directory, "--quantile", "1.5", check=False)
    assert proc.returncode == 2 and "--quantile: quantile must be in [0, 1), got 1.5" in proc.stderr, proc.stderr


def test_verify_names_a_manifest_without_its_shard_list_as_damaged(tmp_path):
    """Every manifest lists its shards ([] when none): one without the list is damaged (verify said
    "OK: 0 shards", rc 0), a ManifestError naming the file and the field, which verify exits 1 with."""
    directory = write_synthetic(tmp_path / "d", [[5]])
    path = directory / "manifest.json"
    obj = json.loads(path.read_text())
    del obj["shards"]
    path.write_text(json.dumps(obj))
    report = verify_dataset(directory)
    assert not report.ok and [(str(f), why) for f, why in report.problems] == [(str(path), "malformed manifest: missing field 'shards'")]
