"""``corridor dataset verify``: every check of a dataset that a reader does not do on open.

Each listed shard is opened through the reader's shard check (schema, episode table, format
version: one decision, in ``datasets.reader``); on top of it, checksums, per-episode flags, returns
against rewards, actions in range and unique episode ids across shards. Files in the directory that
the manifest does not list (a writer's leftover temporary file, an unlisted shard, a shard that
recovery set aside) are no part of the dataset: they are named as notes and do not fail it.
Read-only throughout.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError, ManifestError, ShardError
from datasets.manifest import MANIFEST_NAME, Manifest, sha256_of
from datasets.reader import DEFAULT_CHUNK_CACHE_MB, _Shard
from datasets.schema import ACTION_NVEC
from datasets.writer import SET_ASIDE_SUFFIXES, TMP_SUFFIX


@dataclasses.dataclass
class VerifyReport:
    directory: Path
    shards_checked: int = 0
    steps: int = 0
    episodes: int = 0
    problems: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (file, reason): the dataset is damaged
    notes: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (file, what it is): files beside the dataset

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, file: Path | str, reason: str) -> None:
        self.problems.append((str(file), reason))

    def note(self, file: Path | str, what: str) -> None:
        self.notes.append((str(file), what))


def _check_episodes(shard: _Shard, report: VerifyReport) -> None:
    """Flags, returns and actions of each episode; the episode table itself was checked on open."""
    ep = shard.episodes
    n = len(shard.reward)
    starts, lengths = ep["start"], ep["length"]
    if len(starts) == 0:
        return
    terminated = shard.h5["steps/terminated"][()]
    truncated = shard.h5["steps/truncated"][()]
    ends = starts + lengths - 1
    done = terminated | truncated
    if not done[ends].all():
        bad = int(ep["id"][~done[ends]][0])
        report.add(shard.path, f"episode {bad}: last step is neither terminated nor truncated")
    inner = np.ones(n, bool)
    inner[ends] = False
    if done[inner].any():
        step = int(np.flatnonzero(done & inner)[0])
        report.add(shard.path, f"step {step}: terminated/truncated inside an episode")
    sums = np.add.reduceat(shard.reward.astype(np.float64), starts)
    if not np.allclose(sums, ep["return"], atol=1e-4):
        bad = int(ep["id"][~np.isclose(sums, ep["return"], atol=1e-4)][0])
        report.add(shard.path, f"episode {bad}: stored return differs from the sum of its rewards")
    actions = shard.h5["steps/action"]
    for i in range(0, n, 65536):
        a = actions[i : i + 65536]
        if (a < 0).any() or (a >= np.array(ACTION_NVEC)).any():
            report.add(shard.path, f"actions out of range near step {i}")
            break


def verify_dataset(directory: Path | str, *, checksums: bool = True) -> VerifyReport:
    directory = Path(directory)
    report = VerifyReport(directory)
    try:
        manifest = Manifest.load(directory)
    except ManifestError as exc:
        report.add(exc.path, exc.reason)
        return report
    seen_ids: dict[int, str] = {}
    listed = {MANIFEST_NAME}
    for entry in manifest.shards:
        listed.add(entry.file)
        path = directory / entry.file
        try:
            shard = _Shard(path, entry, DEFAULT_CHUNK_CACHE_MB)
        except ShardError as exc:
            report.add(exc.path, exc.reason)
            continue
        try:
            report.shards_checked += 1
            report.steps += entry.steps
            report.episodes += entry.episodes
            if checksums:
                digest = sha256_of(path)
                if digest != entry.sha256:
                    report.add(path, f"checksum mismatch: sha256 {digest[:16]}…, the manifest says {entry.sha256[:16]}…")
            _check_episodes(shard, report)
            for eid in shard.episodes["id"].tolist():
                if eid in seen_ids:
                    report.add(path, f"episode id {eid} also appears in {seen_ids[eid]}")
                    break
                seen_ids[eid] = entry.file
        except (OSError, KeyError, ValueError, DatasetError) as exc:
            report.add(path, f"unreadable contents ({exc})")
        finally:
            shard.close()
    for path in sorted(directory.iterdir()):
        if path.name in listed:
            continue
        if path.name.endswith(TMP_SUFFIX):
            report.note(path, "leftover temporary file from an interrupted writer (not part of the dataset; safe to delete)")
        elif path.suffix == ".h5":
            report.note(path, "shard file not listed in the manifest (not part of the dataset)")
        elif path.suffix in SET_ASIDE_SUFFIXES:
            report.note(path, f"set aside by recovery: {SET_ASIDE_SUFFIXES[path.suffix]} (not part of the dataset)")
    return report
