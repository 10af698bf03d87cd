"""Writing datasets: one :class:`ShardWriter` per writer process, one :class:`DatasetWriter`
(the coordinator) that owns the manifest.

A shard is written under a temporary name and renamed into place only when it is closed, so no
reader ever opens a half-written file. A shard becomes part of the dataset only when the
coordinator commits its :class:`ShardInfo` to the manifest. Writers on different processes or
machines need nothing from each other but distinct slots (which fix their file names and
episode ids).
"""

from __future__ import annotations

import dataclasses
import datetime
import fcntl
import logging
import os
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from datasets.errors import DatasetError, DatasetExists, ShardError
from datasets.manifest import FORMAT_VERSION, MANIFEST_NAME, SHARD_NAME_RE, Manifest, ShardEntry, check_shard_name, sha256_of
from datasets.reader import _Shard
from datasets.schema import (
    ACTION_NVEC,
    DEFAULT_CODEC,
    DEFAULT_LEVEL,
    EPISODE_FIELDS,
    OBS_CHUNK_FRAMES,
    OBS_SHAPE,
    STEP_FIELDS,
    compression_kwargs,
)

EPISODES_PER_SLOT = 1_000_000  # episode id = slot * EPISODES_PER_SLOT + index in the shard
TMP_SUFFIX = ".tmp"
RUN_CHECKPOINT = "model.pt"  # what marks a training run's directory (training.train.CHECKPOINT: datasets imports no training)
# what recovery renames an unlisted shard to when it will not adopt it (<name><suffix>), and why
SET_ASIDE_SUFFIXES = {
    ".unreadable": "it fails the reader's shard check",
    ".duplicate": "its episode ids are already in the dataset",
}

log = logging.getLogger(__name__)


def shard_file_name(slot: int) -> str:
    return check_shard_name(f"shard-{slot:06d}.h5")


WRITERS_LOCK = ".writers.lock"  # every open shard writer holds it shared; recovery holds it exclusively
RECOVERY_WAIT_S = 60.0  # how long recovery waits for a writer still running (a crashed server's orphaned actor)


def hold_writers_lock(directory: Path, exclusive: bool = False, wait_s: float = 0.0):
    """An open file holding the dataset's writers lock (``flock``: released by ``close()`` or by the
    holder's death, however it dies). Shared: a shard writer. Exclusive: recovery, which so knows
    that no writer of the dataset is alive; it waits up to ``wait_s`` for one, then raises."""
    handle = open(Path(directory) / WRITERS_LOCK, "a+")
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(handle, (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
            return handle
        except BlockingIOError:
            if time.monotonic() >= deadline:
                handle.close()
                raise DatasetError(f"{directory}: a writer of this dataset is still running after {wait_s:g} s "
                                   f"(it holds {WRITERS_LOCK}); recover the dataset once it has stopped") from None
            time.sleep(0.05)


def remove_temporaries(directory: Path, slots: range) -> list[Path]:
    """Delete the temporary files of writers of these slots (a writer known to be dead)."""
    removed = []
    for slot in slots:
        tmp = Path(directory) / f".{shard_file_name(slot)}{TMP_SUFFIX}"
        if tmp.exists():
            tmp.unlink()
            removed.append(tmp)
    return removed


def remove_all_temporaries(directory: Path) -> list[Path]:
    """Delete every writer's temporary file: only when no writer of this dataset can be alive
    (e.g. a server restarting after a crash). Committed shards are never touched."""
    removed = []
    for tmp in sorted(Path(directory).glob(f".*{TMP_SUFFIX}")):
        if tmp.is_file():
            tmp.unlink()
            removed.append(tmp)
    return removed


@dataclasses.dataclass(frozen=True)
class ShardInfo:
    """What a closed shard reports to the coordinator."""

    file: str
    steps: int
    episodes: int
    sha256: str
    bytes: int
    returns: tuple[float, ...]  # per episode, for progress reports

    def entry(self) -> ShardEntry:
        return ShardEntry(self.file, self.steps, self.episodes, self.sha256, self.bytes)


def _open_closed_shard(path: Path) -> tuple[ShardInfo, np.ndarray]:
    """The :class:`ShardInfo` and the episode ids of a shard a writer closed (renamed into place) but
    nobody committed, opened through the reader's shard check: ShardError naming it if it fails.

    Closed shards are whole: ``close()`` trims every column to whole episodes before the rename."""
    path = Path(path)
    shard = _Shard(path, None, chunk_cache_mb=1)
    try:
        ids, lengths, returns = shard.episodes["id"], shard.episodes["length"], shard.episodes["return"]
    finally:
        shard.close()
    info = ShardInfo(path.name, int(lengths.sum()), len(lengths), sha256_of(path), path.stat().st_size,
                     tuple(float(r) for r in returns))
    return info, ids


def read_closed_shard(path: Path) -> ShardInfo:
    """The :class:`ShardInfo` of a shard a writer closed but nobody committed (see :func:`_open_closed_shard`)."""
    return _open_closed_shard(path)[0]


def _committed_episode_ids(directory: Path, listed: set[str]) -> set[int]:
    """The episode ids of the listed shards, read from their ``/episodes/id`` alone (recovery runs at
    every server start: it must not read whole shards). A listed shard that cannot be read gives none;
    the readers and ``verify`` name it."""
    ids: set[int] = set()
    for name in listed:
        try:
            with h5py.File(directory / name, "r") as h5:
                ids.update(h5["episodes/id"][()].tolist())
        except (OSError, KeyError):
            continue
    return ids


def _set_aside(path: Path, suffix: str, reason: str) -> Path:
    """Rename an unlisted shard that recovery will not adopt to ``<name><suffix>`` (never over another file)."""
    target = path.with_name(path.name + suffix)
    k = 1
    while target.exists():
        target, k = path.with_name(f"{path.name}.{k}{suffix}"), k + 1
    os.replace(path, target)
    log.warning("%s: not adopted (%s); set aside as %s", path, reason, target.name)
    return target


class EpisodeBuffer:
    """Collects one episode step by step; a shard writer takes it only once it is whole."""

    def __init__(self, seed: int, policy_id: str, epsilon: float = float("nan")):
        self.seed = int(seed)
        self.policy_id = policy_id
        self.epsilon = float(epsilon)
        self.obs: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.terminated = False
        self.truncated = False
        self.final_obs: np.ndarray | None = None

    def add(self, obs: np.ndarray, action, reward: float, next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        if self.done:
            raise DatasetError("episode already ended: start a new EpisodeBuffer")
        self.obs.append(obs)
        self.actions.append(np.asarray(action, dtype=np.int8))
        self.rewards.append(float(reward))
        self.terminated, self.truncated = bool(terminated), bool(truncated)
        if self.done:
            self.final_obs = next_obs

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def episode_return(self) -> float:
        return float(np.sum(np.asarray(self.rewards, dtype=np.float64)))


def _write_frames(ds: h5py.Dataset, start: int, frames: list[np.ndarray]) -> None:
    """``frames`` into ``ds[start:start + len(frames)]``, one chunk's rows at a time.

    Stacking a whole episode first held a second copy of its frames (up to ~14 MB for a 525-step
    episode) beside the episode buffers: the rollout actors' memory peaks. The file's bytes are the
    same either way (tested): HDF5 compresses whole chunks, whatever the writes that filled them."""
    rows = ds.chunks[0]
    end = start + len(frames)
    a = start
    while a < end:
        b = min(end, (a // rows + 1) * rows)
        ds[a:b] = np.stack(frames[a - start : b - start]).astype(np.uint8, copy=False)
        a = b


class ShardWriter:
    """Appends whole episodes to one shard file; ``close()`` renames it into place."""

    def __init__(self, directory: Path, slot: int, codec: str = DEFAULT_CODEC, level: int | None = None):
        self.directory = Path(directory)
        self.slot = int(slot)
        self.file = shard_file_name(self.slot)
        self.path = self.directory / self.file
        self.tmp_path = self.directory / f".{self.file}{TMP_SUFFIX}"
        if self.path.exists():
            raise DatasetError(f"{self.path}: shard already exists; each slot is written once")
        self._compression = compression_kwargs(codec, level)
        self._lock = hold_writers_lock(self.directory)  # until the shard is renamed into place or dropped
        self._h5 = h5py.File(self.tmp_path, "w", libver="latest")
        self._h5.attrs["format_version"] = FORMAT_VERSION
        self._h5.attrs["codec"] = codec
        steps = self._h5.create_group("steps")
        episodes = self._h5.create_group("episodes")
        self._steps = {}
        for name, (dtype, shape) in STEP_FIELDS.items():
            if name == "obs":
                kw = dict(chunks=(OBS_CHUNK_FRAMES, *shape), **self._compression)
            else:
                kw = dict(chunks=(4096, *shape))
            self._steps[name] = steps.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype, **kw)
        self._episodes = {}
        for name, (dtype, shape) in EPISODE_FIELDS.items():
            if name == "final_obs":
                kw = dict(chunks=(1, *shape), **self._compression)
            else:
                kw = dict(chunks=(1024, *shape))
            self._episodes[name] = episodes.create_dataset(
                name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype, **kw
            )
        # (length, return) of each whole episode written; one append per episode, so an
        # interruption anywhere leaves it describing exactly the whole episodes on disk.
        self._written: list[tuple[int, float]] = []

    @property
    def episodes(self) -> int:
        return len(self._written)

    @property
    def steps(self) -> int:
        return sum(n for n, _ in self._written)

    @property
    def returns(self) -> list[float]:
        return [r for _, r in self._written]

    def add_episode(self, episode: EpisodeBuffer) -> int:
        """Append a whole episode. Returns its dataset-unique id."""
        if not episode.done or episode.final_obs is None:
            raise DatasetError(f"{self.tmp_path}: refusing an unfinished episode ({len(episode)} steps, not ended)")
        if self.episodes >= EPISODES_PER_SLOT:
            raise DatasetError(f"{self.tmp_path}: shard is full ({EPISODES_PER_SLOT} episodes); open a new slot")
        n = len(episode)
        frames = episode.obs  # written one chunk's rows at a time (_write_frames), never stacked whole
        actions = np.stack(episode.actions)
        wrong = next((t for t, f in enumerate(frames) if np.shape(f) != OBS_SHAPE), None)
        if wrong is not None:
            raise DatasetError(f"observation {wrong} of the episode has shape {np.shape(frames[wrong])}, expected {OBS_SHAPE}")
        if actions.shape != (n, len(ACTION_NVEC)) or (actions < 0).any() or (actions >= np.array(ACTION_NVEC)).any():
            raise DatasetError(f"actions must be (T, 4) with values below {ACTION_NVEC}")
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        terminated[-1], truncated[-1] = episode.terminated, episode.truncated
        columns = {
            "action": actions,
            "reward": np.asarray(episode.rewards, dtype=np.float32),
            "terminated": terminated,
            "truncated": truncated,
        }
        start = self.steps
        self._steps["obs"].resize(start + n, axis=0)
        _write_frames(self._steps["obs"], start, frames)
        for name, values in columns.items():
            ds = self._steps[name]
            ds.resize(start + n, axis=0)
            ds[start : start + n] = values
        episode_id = self.slot * EPISODES_PER_SLOT + self.episodes
        row = {
            "id": episode_id,
            "start": start,
            "length": n,
            "return": episode.episode_return,
            "seed": episode.seed,
            "policy_id": episode.policy_id,
            "final_obs": np.asarray(episode.final_obs, dtype=np.uint8),
            "epsilon": episode.epsilon,
        }
        e = self.episodes
        for name, value in row.items():
            ds = self._episodes[name]
            ds.resize(e + 1, axis=0)
            ds[e] = value
        self._written.append((n, row["return"]))
        return episode_id

    def close(self) -> ShardInfo:
        """Finish the file and rename it into place. The shard is not in the dataset until committed."""
        # An interruption inside add_episode may have grown some columns already: cut every
        # column back to the last whole episode so the shard is always consistent.
        steps = self.steps
        for ds in self._steps.values():
            ds.resize(steps, axis=0)
        for ds in self._episodes.values():
            ds.resize(self.episodes, axis=0)
        self._h5.close()
        os.replace(self.tmp_path, self.path)
        self._lock.close()
        return ShardInfo(
            file=self.file,
            steps=steps,
            episodes=self.episodes,
            sha256=sha256_of(self.path),
            bytes=self.path.stat().st_size,
            returns=tuple(self.returns),
        )

    def abort(self) -> None:
        """Drop everything written to this shard (used on cancellation)."""
        try:
            self._h5.close()
        finally:
            self.tmp_path.unlink(missing_ok=True)
            self._lock.close()

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


class DatasetWriter:
    """The coordinator: creates the dataset directory and commits closed shards to the manifest."""

    def __init__(self, directory: Path, manifest: Manifest):
        self.directory = Path(directory)
        self.manifest = manifest

    @staticmethod
    def check_new(directory: Path) -> None:
        """DatasetExists if ``directory`` cannot take a new dataset: it is a file, or holds a dataset or a
        training run already (a new one is written only into a directory of its own, never among another's files)."""
        directory = Path(directory)
        if directory.exists() and not directory.is_dir():
            raise DatasetExists(directory, "a file, not a directory; choose a new directory")
        if (directory / MANIFEST_NAME).exists():
            raise DatasetExists(directory / MANIFEST_NAME, "a dataset already exists here; choose a new directory")
        if (directory / RUN_CHECKPOINT).exists():
            raise DatasetExists(directory, f"a training run (it holds {RUN_CHECKPOINT}), not a dataset; choose a new directory")

    @classmethod
    def create(
        cls,
        directory: Path,
        *,
        env: dict[str, Any],
        policy: dict[str, Any],
        seeds: dict[str, Any],
        codec: str = DEFAULT_CODEC,
        level: int | None = None,
        extra: dict[str, Any] | None = None,
    ) -> "DatasetWriter":
        directory = Path(directory)
        compression_kwargs(codec, level)  # validates the codec name
        cls.check_new(directory)
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a file there, or a place this process cannot write
            raise DatasetError(f"{directory}: cannot create the dataset directory ({exc.strerror or exc})") from None
        manifest = Manifest(
            env=env,
            policy=policy,
            seeds=seeds,
            codec={"name": codec, "level": DEFAULT_LEVEL[codec] if level is None else level},
            created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            extra=extra or {},
        )
        manifest.save(directory)
        return cls(directory, manifest)

    def shard_writer(self, slot: int) -> ShardWriter:
        return ShardWriter(self.directory, slot, self.manifest.codec["name"], self.manifest.codec["level"])

    @classmethod
    def recover(cls, directory: Path, wait_s: float = RECOVERY_WAIT_S) -> tuple["DatasetWriter", list[ShardInfo]]:
        """After a crash of the coordinator: commit the shards that writers had closed (renamed
        into place) but the coordinator had not committed yet, and delete what was still being
        written. Committed shards are not touched. A writer can outlive its crashed server for a
        few seconds (a Ray actor notices late that its node is gone) and go on writing shards, so
        recovery first waits, up to ``wait_s``, until no writer holds the dataset's writers lock.

        A shard is adopted only if it passes the reader's shard check and brings no episode id the
        dataset has already; any other is set aside (renamed ``<name>.unreadable`` or
        ``<name>.duplicate``, logged), so recovery always finishes and the next one does not meet it again."""
        directory = Path(directory)
        writer = cls(directory, Manifest.load(directory))
        with hold_writers_lock(directory, exclusive=True, wait_s=wait_s):
            remove_all_temporaries(directory)
            listed = {s.file for s in writer.manifest.shards}
            candidates = [p for p in sorted(directory.glob("shard-*.h5")) if p.name not in listed and SHARD_NAME_RE.match(p.name)]
            seen = _committed_episode_ids(directory, listed) if candidates else set()  # read only when there is a shard to adopt
            adopted = []
            for path in candidates:
                try:
                    info, ids = _open_closed_shard(path)
                except ShardError as exc:
                    _set_aside(path, ".unreadable", exc.reason)
                    continue
                ids = ids.tolist()
                clash = seen.intersection(ids)
                if clash or len(set(ids)) < len(ids):
                    why = f"episode id {min(clash)} is already in the dataset" if clash else "an episode id appears twice in it"
                    _set_aside(path, ".duplicate", why)
                    continue
                writer._commit(info)
                seen.update(ids)
                adopted.append(info)
        return writer, adopted

    def commit(self, info: ShardInfo) -> None:
        """List a closed shard in the manifest, as a writer (under the writers lock, shared: a commit
        never interleaves with a recovery, and a coordinator that outlived its server fails here
        instead of overwriting the recovered manifest)."""
        with hold_writers_lock(self.directory):
            self._commit(info)

    def _commit(self, info: ShardInfo) -> None:
        if any(s.file == info.file for s in self.manifest.shards):
            raise DatasetError(f"{self.directory / info.file}: shard already committed")
        self.manifest.shards.append(info.entry())
        self.manifest.save(self.directory)
