"""Reading datasets: :class:`TrajectoryDataset` opens a dataset read-only through its manifest.

Only shards listed in the manifest are read; leftover temporary files are ignored. Every shard is
opened with mode ``"r"``, so no reader ever modifies written data. A shard that is missing, the
wrong size, of a newer format version, not the HDF5 the manifest describes, or whose episode table
(equal-length columns, starts and lengths tiling the steps) does not describe its steps raises
:class:`ShardError` naming it; recovery and ``verify`` open shards through the same check. With
``strict=False`` such shards are skipped (and listed in ``skipped``) and the others stay readable.
``verify_checksums=True`` also checks each shard's SHA-256 against the manifest when it is opened
(it reads every byte once). An HDF5 error while reading data later (a shard altered in place, a
failing compression filter) is a :class:`ShardError` naming the shard, the rows and the dataset.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Iterator

import h5py
import hdf5plugin  # noqa: F401  (registers the compression filters for reading)
import numpy as np

from datasets.errors import ShardError
from datasets.manifest import SUPPORTED_VERSIONS, Manifest, ShardEntry, sha256_of
from datasets.schema import EPISODE_FIELDS, OPTIONAL_EPISODE_FIELDS, STEP_FIELDS, STEP_NBYTES

log = logging.getLogger(__name__)

DEFAULT_CHUNK_CACHE_MB = 32


@dataclasses.dataclass
class Episode:
    id: int
    seed: int
    policy_id: str
    obs: np.ndarray  # (T, 3, 72, 128) uint8
    actions: np.ndarray  # (T, 4) int8
    rewards: np.ndarray  # (T,) float32
    terminated: np.ndarray  # (T,) bool
    truncated: np.ndarray  # (T,) bool
    final_obs: np.ndarray  # (3, 72, 128) uint8, the observation after the last step

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def episode_return(self) -> float:
        return float(self.rewards.astype(np.float64).sum())


class _Shard:
    """One open shard file and its episode table.

    ``entry`` None: a shard no manifest lists yet (one that recovery is to adopt), checked on its own."""

    def __init__(self, path: Path, entry: ShardEntry | None, chunk_cache_mb: int, verify_checksum: bool = False):
        self.path = path
        self.entry = entry
        if not path.is_file():
            raise ShardError(path, "missing: listed in the manifest but not on disk" if entry else "missing")
        size = path.stat().st_size
        if entry is not None and size != entry.bytes:
            raise ShardError(path, f"truncated or altered: {size} bytes on disk, the manifest says {entry.bytes}")
        if verify_checksum and entry is not None:
            digest = sha256_of(path)
            if digest != entry.sha256:
                raise ShardError(path, f"checksum mismatch: sha256 {digest[:16]}…, the manifest says {entry.sha256[:16]}… "
                                       "(altered after it was written)")
        try:
            self.h5 = h5py.File(path, "r", rdcc_nbytes=chunk_cache_mb << 20, rdcc_nslots=10007)
        except OSError as exc:
            raise ShardError(path, f"not a readable HDF5 file ({exc})") from exc
        try:
            self._check_version()
            self._check_schema()
            n_episodes = len(self.h5["episodes/id"])
            self.episodes = {name: self.h5["episodes"][name][()] if name in self.h5["episodes"] else
                             np.full(n_episodes, OPTIONAL_EPISODE_FIELDS[name], EPISODE_FIELDS[name][0])
                             for name in EPISODE_FIELDS if name != "final_obs"}
            self.episodes["policy_id"] = np.array([p.decode() if isinstance(p, bytes) else p for p in self.episodes["policy_id"]])
            self.reward = self.h5["steps/reward"][()]
            self._check_episode_table()
        except ShardError:
            self.h5.close()
            raise
        except (OSError, KeyError, ValueError) as exc:
            self.h5.close()
            raise ShardError(path, f"unreadable contents ({exc})") from exc

    def _check_version(self) -> None:
        version = self.h5.attrs.get("format_version")
        if version is not None and int(version) not in SUPPORTED_VERSIONS:
            raise ShardError(self.path, f"format version {int(version)}: this corridor reads versions "
                                        f"{list(SUPPORTED_VERSIONS)} (a newer version needs a newer corridor)")

    def _check_schema(self) -> None:
        for group, fields in (("steps", STEP_FIELDS), ("episodes", EPISODE_FIELDS)):
            for name, (dtype, shape) in fields.items():
                key = f"{group}/{name}"
                if group == "episodes" and name in OPTIONAL_EPISODE_FIELDS and key not in self.h5:
                    continue
                if key not in self.h5:
                    raise ShardError(self.path, f"schema: dataset /{key} is missing")
                ds = self.h5[key]
                if ds.shape[1:] != shape:
                    raise ShardError(self.path, f"schema: /{key} has item shape {ds.shape[1:]}, expected {shape}")
                if dtype.kind != "O" and ds.dtype != dtype:
                    raise ShardError(self.path, f"schema: /{key} has dtype {ds.dtype}, expected {dtype}")
        n = len(self.h5["steps/reward"])
        for name in STEP_FIELDS:
            if len(self.h5[f"steps/{name}"]) != n:
                raise ShardError(self.path, f"schema: /steps/{name} has {len(self.h5[f'steps/{name}'])} rows, /steps/reward {n}")
        e = len(self.h5["episodes/id"])
        for name in EPISODE_FIELDS:
            key = f"episodes/{name}"
            if key in self.h5 and len(self.h5[key]) != e:
                raise ShardError(self.path, f"episode table: /{key} has {len(self.h5[key])} rows, /episodes/id {e}")
        if self.entry is not None and (n != self.entry.steps or e != self.entry.episodes):
            raise ShardError(
                self.path, f"holds {n} steps / {e} episodes, the manifest says {self.entry.steps} / {self.entry.episodes}"
            )

    def _check_episode_table(self) -> None:
        """Episode i starts where episode i - 1 ends, and the episodes cover exactly the shard's steps."""
        n = len(self.reward)
        starts, lengths = self.episodes["start"], self.episodes["length"]
        if (lengths <= 0).any():
            i = int(np.flatnonzero(lengths <= 0)[0])
            raise ShardError(self.path, f"episode table: episode {self.episodes['id'][i]} has length {lengths[i]}")
        expected = np.cumsum(lengths) - lengths  # each episode starts where the ones before it end
        if not np.array_equal(starts, expected):
            i = int(np.flatnonzero(starts != expected)[0])
            raise ShardError(self.path, f"episode table: episode {self.episodes['id'][i]} starts at step {starts[i]}, "
                                        f"the lengths before it say {expected[i]}")
        if int(lengths.sum()) != n:
            raise ShardError(self.path, f"episode table: the episodes cover {int(lengths.sum())} steps, the shard holds {n}")

    def column(self, field: str, rows: slice | int = slice(None)) -> np.ndarray:
        """Rows of ``/steps/<field>`` (or ``/episodes/final_obs``); HDF5 errors become ShardError."""
        key = "episodes/final_obs" if field == "final_obs" else f"steps/{field}"
        try:
            return self.h5[key][rows]
        except (OSError, KeyError, ValueError) as exc:  # h5py: "Can't read data (filter returned failure)"
            where = f"rows {rows.start or 0}..{rows.stop}" if isinstance(rows, slice) else f"row {rows}"
            raise ShardError(self.path, f"cannot read /{key} {where} of dataset {self.path.parent} ({exc}); "
                                        "the shard was altered or damaged after it was written: "
                                        "run `corridor dataset verify`") from None

    def close(self) -> None:
        self.h5.close()


class TrajectoryDataset:
    """A read-only view of a dataset: steps of all shards concatenated in shard-name order (not commit order, which depends on timing)."""

    def __init__(self, directory: Path, manifest: Manifest, shards: list[_Shard], skipped: list[ShardError]):
        self.directory = directory
        self.manifest = manifest
        self.shards = shards
        self.skipped = skipped
        lengths = [len(s.reward) for s in shards]
        self._shard_offsets = np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)])
        self.num_steps = int(self._shard_offsets[-1])

        def cat(field, dtype=None):
            parts = [s.episodes[field] for s in shards]
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype or np.int64)

        self.episode_ids = cat("id", np.int64)
        self.episode_lengths = cat("length", np.int64)
        self.episode_returns = cat("return", np.float64)
        self.episode_seeds = cat("seed", np.int64)
        self.episode_epsilons = cat("epsilon", np.float64)
        self.episode_policy_ids = np.concatenate([s.episodes["policy_id"] for s in shards]) if shards else np.zeros(0, str)
        self.episode_starts = (
            np.concatenate([s.episodes["start"] + off for s, off in zip(shards, self._shard_offsets[:-1])]).astype(np.int64)
            if shards
            else np.zeros(0, np.int64)
        )
        self.episode_ends = self.episode_starts + self.episode_lengths  # exclusive
        self.rewards = np.concatenate([s.reward for s in shards]) if shards else np.zeros(0, np.float32)
        self.returns_to_go, self.timesteps = self._per_step_tables()
        self._memory: dict[str, np.ndarray] = {}

    def _per_step_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """Undiscounted float returns-to-go and in-episode timesteps for every step."""
        rtg = np.empty(self.num_steps, dtype=np.float32)
        timesteps = np.empty(self.num_steps, dtype=np.int64)
        r64 = self.rewards.astype(np.float64)
        for a, b in zip(self.episode_starts, self.episode_ends):
            rtg[a:b] = np.cumsum(r64[a:b][::-1])[::-1]
            timesteps[a:b] = np.arange(b - a)
        return rtg, timesteps

    @classmethod
    def open(cls, directory: Path | str, *, strict: bool = True, chunk_cache_mb: int = DEFAULT_CHUNK_CACHE_MB,
             verify_checksums: bool = False) -> "TrajectoryDataset":
        directory = Path(directory)
        manifest = Manifest.load(directory)
        shards: list[_Shard] = []
        skipped: list[ShardError] = []
        for entry in sorted(manifest.shards, key=lambda e: e.file):  # name order: the same steps whatever the commit order
            try:
                shards.append(_Shard(directory / entry.file, entry, chunk_cache_mb, verify_checksums))
            except ShardError as exc:
                if strict:
                    for s in shards:
                        s.close()
                    raise
                log.warning("skipping bad shard: %s", exc)
                skipped.append(exc)
        return cls(directory, manifest, shards, skipped)

    # -- steps ------------------------------------------------------------------------------

    def load_into_memory(self, fields: tuple[str, ...] = ("obs", "action")) -> "TrajectoryDataset":
        """Read whole step columns into RAM; later reads of those fields never touch the files.

        Observations are kept channels-last, (N, 72, 128, 3): ``read`` still returns (n, 3, 72, 128),
        as a strided view, which a channels-last CNN consumes without a transposing copy."""
        for name in fields:
            if name in self._memory:
                continue
            dtype, shape = STEP_FIELDS[name]
            if name == "obs":
                hwc = np.empty((self.num_steps, shape[1], shape[2], shape[0]), dtype)  # (N, H, W, C)
                for shard, off in zip(self.shards, self._shard_offsets[:-1]):
                    for a in range(0, len(shard.reward), 4096):  # a slab at a time: no second full-size copy
                        slab = shard.column("obs", slice(a, a + 4096))
                        hwc[off + a : off + a + len(slab)] = slab.transpose(0, 2, 3, 1)
                self._memory[name] = hwc.transpose(0, 3, 1, 2)  # (N, C, H, W) view, channels-last strides
            else:
                self._memory[name] = np.concatenate([s.column(name) for s in self.shards]) if self.shards else np.zeros((0, *shape), dtype)
        return self

    @property
    def obs_channels_last(self) -> bool:
        """True when in-memory observations are stored (N, H, W, C) behind their (N, C, H, W) view."""
        return "obs" in self._memory

    @property
    def in_memory(self) -> tuple[str, ...]:
        return tuple(self._memory)

    def read(self, field: str, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of a step column, across shard boundaries."""
        if field not in STEP_FIELDS:
            raise KeyError(f"unknown step field {field!r}; fields are {', '.join(STEP_FIELDS)}")
        if not 0 <= start <= stop <= self.num_steps:
            raise IndexError(f"step range [{start}, {stop}) outside [0, {self.num_steps})")
        if field in self._memory:
            return self._memory[field][start:stop]
        first = int(np.searchsorted(self._shard_offsets, start, side="right")) - 1
        parts = []
        pos = start
        i = first
        while pos < stop:
            off, end = self._shard_offsets[i], self._shard_offsets[i + 1]
            take = min(stop, end)
            if take > pos:
                parts.append(self.shards[i].column(field, slice(int(pos - off), int(take - off))))
            pos = take
            i += 1
        if len(parts) == 1:
            return parts[0]
        if not parts:
            dtype, shape = STEP_FIELDS[field]
            return np.zeros((0, *shape), dtype)
        return np.concatenate(parts)

    # -- episodes ---------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ids)

    def episode(self, index: int) -> Episode:
        a, b = int(self.episode_starts[index]), int(self.episode_ends[index])
        shard_index = int(np.searchsorted(self._shard_offsets, a, side="right")) - 1
        local = int(np.searchsorted(self.shards[shard_index].episodes["start"], a - self._shard_offsets[shard_index]))
        return Episode(
            id=int(self.episode_ids[index]),
            seed=int(self.episode_seeds[index]),
            policy_id=str(self.episode_policy_ids[index]),
            obs=self.read("obs", a, b),
            actions=self.read("action", a, b),
            rewards=self.read("reward", a, b),
            terminated=self.read("terminated", a, b),
            truncated=self.read("truncated", a, b),
            final_obs=self.shards[shard_index].column("final_obs", local),
        )

    def iter_episodes(self) -> Iterator[Episode]:
        for i in range(self.num_episodes):
            yield self.episode(i)

    # -- summary ----------------------------------------------------------------------------

    def summary(self) -> dict:
        """What ``corridor dataset info`` prints."""
        returns = self.episode_returns
        lengths = self.episode_lengths
        disk = sum(s.path.stat().st_size for s in self.shards)
        raw = self.num_steps * STEP_NBYTES

        def stats(x: np.ndarray) -> dict:
            if len(x) == 0:
                return {}
            p = np.percentile(x, [5, 25, 50, 75, 95])
            return {
                "mean": float(x.mean()),
                "std": float(x.std()),
                "min": float(x.min()),
                "max": float(x.max()),
                **{f"p{q}": float(v) for q, v in zip((5, 25, 50, 75, 95), p)},
            }

        by_epsilon = {}
        known = ~np.isnan(self.episode_epsilons)
        for eps in np.unique(self.episode_epsilons[known]):
            pick = self.episode_epsilons == eps
            by_epsilon[f"{eps:g}"] = {"episodes": int(pick.sum()), "steps": int(lengths[pick].sum()), **stats(returns[pick])}
        return {
            "path": str(self.directory),
            "episodes": self.num_episodes,
            "steps": self.num_steps,
            "shards": len(self.shards),
            "skipped_shards": [str(e) for e in self.skipped],
            "return": stats(returns),
            "length": stats(lengths.astype(np.float64)),
            "return_by_epsilon": by_epsilon,
            "bytes_on_disk": disk,
            "raw_bytes": raw,
            "compression_ratio": raw / disk if disk else None,
            "codec": self.manifest.codec,
            "provenance": {
                "created": self.manifest.created,
                "env": self.manifest.env,
                "policy": self.manifest.policy,
                "seeds": self.manifest.seeds,
                **({"extra": self.manifest.extra} if self.manifest.extra else {}),
            },
        }

    def close(self) -> None:
        for s in self.shards:
            s.close()

    def __enter__(self) -> "TrajectoryDataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

