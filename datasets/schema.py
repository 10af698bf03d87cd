"""The fields of a shard, their dtypes and shapes, and the compression codecs.

A shard is one HDF5 file holding whole episodes, steps concatenated:

    /steps/obs          (N, 3, 72, 128) uint8   compressed, chunks of 16 frames
    /steps/action       (N, 4)          int8    (turn, move, strafe, attack)
    /steps/reward       (N,)            float32 scaled reward (x0.01, Sample Factory units)
    /steps/terminated   (N,)            bool
    /steps/truncated    (N,)            bool
    /episodes/id        (E,)            int64   unique in the dataset
    /episodes/start     (E,)            int64   first step of the episode in this shard
    /episodes/length    (E,)            int64
    /episodes/return    (E,)            float64 sum of the episode's scaled rewards
    /episodes/seed      (E,)            int64   the environment seed of the episode
    /episodes/policy_id (E,)            str
    /episodes/final_obs (E, 3, 72, 128) uint8   the observation after the last step
    /episodes/epsilon   (E,)            float32 the episode's epsilon (random sub-action rate); optional:
                                                shards written before it read as NaN
"""

from __future__ import annotations

import h5py
import hdf5plugin
import numpy as np

OBS_SHAPE = (3, 72, 128)
ACTION_NVEC = (3, 3, 3, 2)  # turn (-, L, R), move (-, F, B), strafe (-, SL, SR), attack (-, A)
MAX_SEED = 2**31 - 1  # every seed (a rollout's, a training's, an evaluation's) is in [0, MAX_SEED]: what numpy and torch take everywhere
OBS_CHUNK_FRAMES = 16

STEP_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "obs": (np.dtype(np.uint8), OBS_SHAPE),
    "action": (np.dtype(np.int8), (len(ACTION_NVEC),)),
    "reward": (np.dtype(np.float32), ()),
    "terminated": (np.dtype(np.bool_), ()),
    "truncated": (np.dtype(np.bool_), ()),
}

EPISODE_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "id": (np.dtype(np.int64), ()),
    "start": (np.dtype(np.int64), ()),
    "length": (np.dtype(np.int64), ()),
    "return": (np.dtype(np.float64), ()),
    "seed": (np.dtype(np.int64), ()),
    "policy_id": (h5py.string_dtype("utf-8"), ()),
    "final_obs": (np.dtype(np.uint8), OBS_SHAPE),
    "epsilon": (np.dtype(np.float32), ()),
}
OPTIONAL_EPISODE_FIELDS = {"epsilon": np.nan}  # absent in older shards: read as this value

# Raw bytes per step, for compression ratios.
STEP_NBYTES = sum(int(np.prod(shape, dtype=np.int64)) * dtype.itemsize for dtype, shape in STEP_FIELDS.values())

CODECS = ("zstd", "lz4", "gzip", "none")
DEFAULT_CODEC = "zstd"
DEFAULT_LEVEL = {"zstd": 3, "gzip": 4, "lz4": None, "none": None}


def compression_kwargs(codec: str, level: int | None = None) -> dict:
    """h5py ``create_dataset`` keyword arguments for a codec name."""
    if codec not in CODECS:
        raise ValueError(f"unknown codec {codec!r}; choose one of {', '.join(CODECS)}")
    level = DEFAULT_LEVEL[codec] if level is None else level
    if codec == "zstd":
        return dict(hdf5plugin.Zstd(clevel=level))
    if codec == "lz4":
        return dict(hdf5plugin.LZ4())
    if codec == "gzip":
        return {"compression": "gzip", "compression_opts": level}
    return {}
