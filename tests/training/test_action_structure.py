"""The action-structure analytics on real HDF5 datasets written by DatasetWriter: counts against a
hand computation, planted structure recovered, independent sub-actions grouped with nothing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import run_cli
from datasets import DatasetWriter, EpisodeBuffer, TrajectoryDataset, verify_dataset
from datasets.writer import WRITERS_LOCK
from training.action_structure import VALUES, StructureSettings, affinity_matrix, analyse, resolve_groups, write_report
from training.config import preset_config

FRAME = np.zeros((3, 72, 128), np.uint8)


def write_dataset(directory, episodes):
    """episodes: (actions (T, 4), return, epsilon) each; every step gets return / T as its reward."""
    writer = DatasetWriter.create(directory, env={"id": "synthetic"}, policy={"id": "synthetic"}, seeds={})
    shard = writer.shard_writer(0)
    for k, (actions, ret, eps) in enumerate(episodes):
        ep = EpisodeBuffer(seed=k, policy_id="synthetic", epsilon=eps)
        for t, a in enumerate(actions):
            ep.add(FRAME, a, ret / len(actions), FRAME, t == len(actions) - 1, False)
        shard.add_episode(ep)
    writer.commit(shard.close())
    return directory


FIVE_STEPS = [([(0, 1, 2, 1), (1, 1, 0, 1), (0, 1, 2, 0)], 3.0, 0.0),  # episode A: return 3, epsilon 0
              ([(2, 0, 0, 0), (1, 2, 0, 1)], 0.0, 1.0)]  # episode B: return 0, epsilon 1

# value indices: turn 0-2 (none, left, right), move 3-5 (none, forward, backward), strafe 6-8, attack 9-10.
# the five steps take {0,4,8,10}, {1,4,6,10}, {0,4,8,9}, {2,3,6,9}, {1,5,6,10}; C[i][j] counted by hand:
FIVE_STEP_COOCCURRENCE = [
    [2, 0, 0, 0, 2, 0, 0, 0, 2, 1, 1],
    [0, 2, 0, 0, 1, 1, 2, 0, 0, 0, 2],
    [0, 0, 1, 1, 0, 0, 1, 0, 0, 1, 0],
    [0, 0, 1, 1, 0, 0, 1, 0, 0, 1, 0],
    [2, 1, 0, 0, 3, 0, 1, 0, 2, 1, 2],
    [0, 1, 0, 0, 0, 1, 1, 0, 0, 0, 1],
    [0, 2, 1, 1, 1, 1, 3, 0, 0, 1, 2],
    [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
    [2, 0, 0, 0, 2, 0, 0, 0, 2, 1, 1],
    [1, 0, 1, 1, 1, 0, 1, 0, 1, 2, 0],
    [1, 2, 0, 0, 2, 1, 2, 0, 1, 0, 3],
]


def test_counts_of_a_five_step_dataset_match_a_hand_computation(tmp_path):
    with TrajectoryDataset.open(write_dataset(tmp_path / "five", FIVE_STEPS)) as ds:
        result = analyse(ds)
    whole = result["subsets"]["all"]
    assert whole["steps"] == 5 and whole["episodes"] == 2
    assert whole["cooccurrence"] == FIVE_STEP_COOCCURRENCE
    assert whole["marginals"] == pytest.approx([0.4, 0.4, 0.2, 0.2, 0.6, 0.2, 0.6, 0.0, 0.4, 0.4, 0.6])
    # strafe x attack: (none, none) 1, (none, fire) 2, (right, none) 1, (right, fire) 1 of 5 steps
    mi = 0.2 * math.log(0.2 / (0.6 * 0.4)) + 0.4 * math.log(0.4 / (0.6 * 0.6)) + 0.2 * math.log(0.2 / (0.4 * 0.4)) \
        + 0.2 * math.log(0.2 / (0.4 * 0.6))
    h = -(0.6 * math.log(0.6) + 0.4 * math.log(0.4))  # both sub-actions take their values 3:2
    nmi = np.array(whole["nmi"])
    assert nmi[2, 3] == pytest.approx(mi / h) and nmi[3, 2] == pytest.approx(mi / h)
    assert np.allclose(np.diag(nmi), 1.0) and np.allclose(nmi, nmi.T)
    # PPMI of turn:left and attack:fire: P = 2/5 against (2/5)(3/5) -> log(5/3); strafe:left never taken -> 0
    ppmi = affinity_matrix(np.array(FIVE_STEP_COOCCURRENCE), 5)
    assert ppmi[VALUES.index("turn:left"), VALUES.index("attack:fire")] == pytest.approx(math.log(5 / 3))
    assert not ppmi[VALUES.index("strafe:left")].any() and not np.diag(ppmi).any()
    assert ppmi[VALUES.index("turn:none"), VALUES.index("turn:left")] == 0.0  # never within a sub-action
    # the subsets: episode A alone is "successful" (return 3 >= the 0.75 quantile 2.25), and one per epsilon
    assert set(result["subsets"]) == {"all", "successful", "epsilon=0", "epsilon=1"}
    top = result["subsets"]["successful"]
    assert top["steps"] == 3 and top["episodes"] == 1 and top["return_threshold"] == pytest.approx(2.25)
    assert top["marginals"][:3] == pytest.approx([2 / 3, 1 / 3, 0.0])
    assert result["subsets"]["epsilon=1"]["cooccurrence"][2][3] == 1 and result["subsets"]["epsilon=1"]["steps"] == 2


def _planted(n, rng):
    """Attack only while turning (and then at random); strafe only while not moving (and move and strafe never both)."""
    turn = rng.integers(0, 3, n)
    attack = np.where(turn > 0, rng.integers(0, 2, n), 0)
    move = rng.integers(0, 3, n)
    strafe = np.where(move > 0, 0, rng.integers(0, 3, n))
    return np.stack([turn, move, strafe, attack], 1)


def _episodes(actions, rng, length=200):
    return [(actions[i:i + length], float(rng.normal(10, 3)), float("nan")) for i in range(0, len(actions), length)]


def test_planted_structure_is_recovered(tmp_path):
    rng = np.random.default_rng(0)
    directory = write_dataset(tmp_path / "planted", _episodes(_planted(4000, rng), rng))
    with TrajectoryDataset.open(directory) as ds:
        result = analyse(ds)
        config = resolve_groups(preset_config("tiny", variant="grouped", groups="auto"), ds)
    assert set(result["subsets"]) == {"all", "successful"}  # no epsilon recorded: no split
    for name in ("all", "successful"):
        sub = result["subsets"][name]
        assert sub["groups"] == [["turn", "attack"], ["move", "strafe"]], (name, sub["groups"])
        nmi = np.array(sub["nmi"])
        assert nmi[0, 3] > 0.2 and nmi[1, 2] > 0.1 and max(nmi[0, 1], nmi[0, 2], nmi[1, 3], nmi[2, 3]) < 0.01
        kept = [c for c in sub["spectral"]["clusters"] if c["kept"]]
        assert len(kept) >= 2 and sub["spectral"]["k"] >= 2
        for cluster in kept:  # no cluster mixes the two planted blocks
            dims = {v.split(":")[0] for v in cluster["values"]}
            assert dims <= {"turn", "attack"} or dims <= {"move", "strafe"}, cluster
        assert {"turn:left", "attack:fire"} <= set(next(c["values"] for c in kept if "attack:fire" in c["values"]))
    assert result["groups"] == [["turn", "attack"], ["move", "strafe"]] and result["groups_from"] == "successful"
    assert config.model.groups == (("turn", "attack"), ("move", "strafe")) and config.model.tokens_per_step == 4


def test_independent_uniform_sub_actions_claim_no_grouping(tmp_path):
    rng = np.random.default_rng(1)
    actions = np.stack([rng.integers(0, n, 4000) for n in (3, 3, 3, 2)], 1)
    with TrajectoryDataset.open(write_dataset(tmp_path / "independent", _episodes(actions, rng))) as ds:
        result = analyse(ds)
    for sub in result["subsets"].values():
        nmi = np.array(sub["nmi"])
        assert nmi[~np.eye(4, dtype=bool)].max() < 0.005, nmi
        assert sub["groups"] == [["turn"], ["move"], ["strafe"], ["attack"]]
    assert result["groups"] == [["turn"], ["move"], ["strafe"], ["attack"]]


def test_report_writes_json_and_the_three_figures_per_subset(tmp_path):
    rng = np.random.default_rng(2)
    episodes = [(e[0], e[1], eps) for e, eps in zip(_episodes(_planted(1200, rng), rng), (0.0, 0.5) * 3)]
    with TrajectoryDataset.open(write_dataset(tmp_path / "d", episodes)) as ds:
        result = analyse(ds, StructureSettings(quantile=0.5))
    paths = write_report(result, tmp_path / "report")
    assert set(result["subsets"]) == {"all", "successful", "epsilon=0", "epsilon=0.5"}
    names = {p.name for p in paths}
    for tag in ("all", "successful", "epsilon-0", "epsilon-0.5"):
        assert {f"cooccurrence-{tag}.png", f"eigenvalues-{tag}.png", f"embedding-{tag}.png"} <= names
    for p in paths:
        assert p.stat().st_size > 0
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((tmp_path / "report" / "actions.json").read_text())
    assert saved["values"] == list(VALUES) and saved["settings"]["quantile"] == 0.5 and saved["dataset"] == "d"


def test_bad_settings_are_refused_naming_the_choices():
    with pytest.raises(ValueError, match="unknown affinity 'cosine'; choose one of ppmi, counts"):
        StructureSettings(affinity="cosine")
    with pytest.raises(ValueError, match=r"quantile must be in \[0, 1\), got 1.5"):
        StructureSettings(quantile=1.5)


def test_the_cli_prints_the_structure_writes_the_report_and_refuses_bad_settings(tmp_path):
    rng = np.random.default_rng(3)
    directory = write_dataset(tmp_path / "planted", _episodes(_planted(2000, rng), rng))
    text = run_cli("dataset", "actions", directory, "--out", tmp_path / "report").stdout
    assert "auto groups  turn+attack,move+strafe  (from the successful episodes)" in text
    assert "silhouette" in text and "NMI" in text and (tmp_path / "report" / "eigenvalues-all.png").is_file()
    as_json = json.loads(run_cli("dataset", "actions", directory, "--json", "--quantile", "0.5").stdout)
    assert as_json["groups"] == [["turn", "attack"], ["move", "strafe"]] and as_json["settings"]["quantile"] == 0.5
    bad = run_cli("dataset", "actions", directory, "--quantile", "2", check=False)
    assert bad.returncode == 2 and "quantile must be in [0, 1), got 2.0" in bad.stderr


def test_the_cached_analysis_is_computed_once_per_manifest_beside_it(tmp_path, monkeypatch):
    import threading

    from datasets import Manifest
    from training import action_structure

    rng = np.random.default_rng(4)
    directory = write_dataset(tmp_path / "d", _episodes(_planted(1000, rng), rng))
    calls = []
    real = action_structure.analyse
    monkeypatch.setattr(action_structure, "analyse", lambda ds, settings: calls.append(1) or real(ds, settings))
    with TrajectoryDataset.open(directory) as ds:
        results = [None] * 4
        threads = [threading.Thread(target=lambda i=i: results.__setitem__(i, action_structure.cached_analysis(ds)))
                   for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(calls) == 1 and all(r == results[0] for r in results)  # concurrent first requests: computed once
        assert action_structure.cached_analysis(ds) == results[0] and len(calls) == 1
    cache = directory / action_structure.CACHE_NAME
    assert json.loads(cache.read_text())["manifest_sha256"] == results[0]["manifest_sha256"]
    written = sorted(p.name for p in directory.iterdir() if p.name != WRITERS_LOCK)  # the lock: the shard writers'
    assert written == sorted(["manifest.json", "shard-000000.h5", cache.name])
    # the manifest changes (a shard committed later): the cache is stale and computed again
    writer = DatasetWriter(directory, Manifest.load(directory))
    shard = writer.shard_writer(1)
    ep = EpisodeBuffer(seed=99, policy_id="synthetic")
    for t in range(50):
        ep.add(FRAME, (0, 0, 0, 0), 0.0, FRAME, t == 49, False)
    shard.add_episode(ep)
    writer.commit(shard.close())
    with TrajectoryDataset.open(directory) as ds:
        again = action_structure.cached_analysis(ds)
    assert len(calls) == 2 and again["steps"] == 1050 and again["manifest_sha256"] != results[0]["manifest_sha256"]
    assert verify_dataset(directory).ok  # the cache is no part of the dataset
