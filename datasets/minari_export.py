"""Export a corridor dataset in Minari's HDF5 layout, loadable with ``minari.load_dataset``.

Layout written (Minari 0.5.x, ``data_format: hdf5``)::

    ROOT/<dataset_id>/data/metadata.json
    ROOT/<dataset_id>/data/main_data.hdf5     episode_<i>/{observations, actions/_index_0..3,
                                              rewards, terminations, truncations}

Observations have T+1 rows (the final observation appended), as Minari expects. They are
gzip-compressed because a reader of Minari's files loads only h5py's built-in filters. The spaces
are serialised in Minari's JSON form here, so this module needs neither minari nor gymnasium. The
caller passes the environment's ``env_spec`` (gymnasium's ``EnvSpec.to_json()``; datasets does not
know the environment's code), so ``recover_environment()`` can build it.

The export is written into a temporary folder beside ``data`` and renamed into place when whole;
a failed export removes it (and the folders it created), so it leaves nothing to refuse a rerun.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from pathlib import Path

import h5py
import numpy as np

from datasets.errors import DatasetExists
from datasets.reader import TrajectoryDataset
from datasets.schema import ACTION_NVEC, OBS_CHUNK_FRAMES, OBS_SHAPE

MINARI_FORMAT_VERSION = "0.5.3"
DATASET_ID_RE = re.compile(r"^(?:[a-z0-9][a-z0-9_-]*/)?[a-z0-9][a-z0-9_-]*-v\d+$")


def _box_json() -> dict:
    return {
        "type": "Box",
        "dtype": "uint8",
        "shape": list(OBS_SHAPE),
        "low": np.zeros(OBS_SHAPE, np.uint8).tolist(),
        "high": np.full(OBS_SHAPE, 255, np.uint8).tolist(),
    }


def _tuple_json() -> dict:
    return {
        "type": "Tuple",
        "subspaces": [{"type": "Discrete", "dtype": "int64", "start": 0, "n": int(n)} for n in ACTION_NVEC],
    }


def minari_data_dir(root: Path | str, dataset_id: str) -> Path:
    """The folder ``dataset_id`` is exported to under ``root``. ValueError for an id not of Minari's
    form (never a path), DatasetExists if that folder is there already."""
    if not DATASET_ID_RE.match(dataset_id):
        raise ValueError(
            f"invalid Minari dataset id {dataset_id!r}: expected '[namespace/]name-v<version>' "
            "in lower-case letters, digits, '_' and '-'"
        )
    data_dir = Path(root) / dataset_id / "data"
    if data_dir.exists():
        raise DatasetExists(data_dir, "already exists; choose another dataset id or root")
    return data_dir


def export_minari(dataset: TrajectoryDataset, root: Path | str, dataset_id: str, *, env_spec: str | None = None,
                  gzip_level: int = 1) -> Path:
    """Write ``dataset`` under ``root/dataset_id/data``; returns that data directory.

    ``env_spec``: the JSON of the gymnasium ``EnvSpec`` that made the data (Minari's ``env_spec``)."""
    data_dir = minari_data_dir(root, dataset_id)
    created = [p for p in (data_dir.parent, *data_dir.parent.parents) if not p.exists()]  # innermost first
    tmp = data_dir.with_name(f".{data_dir.name}.{os.getpid()}.tmp")
    try:
        tmp.mkdir(parents=True)
        _write(dataset, tmp, dataset_id, env_spec, gzip_level)
        os.rename(tmp, data_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        for folder in created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    return data_dir


def _write(dataset: TrajectoryDataset, data_dir: Path, dataset_id: str, env_spec: str | None, gzip_level: int) -> None:
    with h5py.File(data_dir / "main_data.hdf5", "w", track_order=True) as f:
        for i, ep in enumerate(dataset.iter_episodes()):
            g = f.create_group(f"episode_{i}")
            g.attrs["id"] = i
            g.attrs["total_steps"] = len(ep)
            g.attrs["seed"] = ep.seed
            obs = np.concatenate([ep.obs, ep.final_obs[None]])
            g.create_dataset(
                "observations", data=obs, chunks=(min(OBS_CHUNK_FRAMES, len(obs)), *OBS_SHAPE),
                compression="gzip", compression_opts=gzip_level,
            )
            actions = g.create_group("actions")
            for k in range(len(ACTION_NVEC)):
                actions.create_dataset(f"_index_{k}", data=ep.actions[:, k].astype(np.int64))
            g.create_dataset("rewards", data=ep.rewards.astype(np.float64))
            g.create_dataset("terminations", data=ep.terminated)
            g.create_dataset("truncations", data=ep.truncated)
    metadata = {
        "dataset_id": dataset_id,
        "data_format": "hdf5",
        "minari_version": MINARI_FORMAT_VERSION,
        "total_episodes": dataset.num_episodes,
        "total_steps": dataset.num_steps,
        "observation_space": json.dumps(_box_json()),
        "action_space": json.dumps(_tuple_json()),
        "algorithm_name": str(dataset.manifest.policy.get("id", "unknown")),
        "dataset_size": round((data_dir / "main_data.hdf5").stat().st_size / 1e6, 1),
        **({"env_spec": env_spec} if env_spec is not None else {}),
        "corridor_provenance": {"source": dataset.directory.name, "manifest_sha256": dataset.manifest.sha256(), "env": dataset.manifest.env, "policy": dataset.manifest.policy},
    }
    (data_dir / "metadata.json").write_text(json.dumps(metadata))
