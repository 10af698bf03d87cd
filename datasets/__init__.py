"""corridor's trajectory dataset format: schema, shard writer, reader, manifest, samplers.

This package owns the on-disk format alone. It imports only numpy, h5py and hdf5plugin, so
everything above it (workers, training, services) can rely on it without pulling in torch or
ViZDoom.

Note: ``datasets`` is also the import name of Hugging Face's library. Inside this project the
name means this package; the test suite checks that ``import datasets`` resolves here.
"""

from datasets.errors import DatasetError, DatasetExists, ManifestError, ShardError
from datasets.manifest import FORMAT_VERSION, Manifest, ShardEntry
from datasets.reader import Episode, TrajectoryDataset
from datasets.sampler import ContextWindowSampler, WindowBatch
from datasets.schema import ACTION_NVEC, CODECS, OBS_SHAPE
from datasets.verify import VerifyReport, verify_dataset
from datasets.writer import DatasetWriter, EpisodeBuffer, ShardInfo, ShardWriter

IS_CORRIDOR_DATASETS = True  # lets callers (and the shadowing test) tell us apart from HF datasets

__all__ = [
    "ACTION_NVEC",
    "CODECS",
    "ContextWindowSampler",
    "DatasetError",
    "DatasetExists",
    "DatasetWriter",
    "Episode",
    "EpisodeBuffer",
    "FORMAT_VERSION",
    "IS_CORRIDOR_DATASETS",
    "Manifest",
    "ManifestError",
    "OBS_SHAPE",
    "ShardEntry",
    "ShardError",
    "ShardInfo",
    "ShardWriter",
    "TrajectoryDataset",
    "VerifyReport",
    "WindowBatch",
    "verify_dataset",
]
