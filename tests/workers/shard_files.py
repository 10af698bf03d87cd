"""What the rollout tests read back from a dataset directory: the committed shards' checksums, and
which worker stream wrote a shard (file names are ``shard_file_name(slot)``, slots ``slots_of(stream)``)."""

from __future__ import annotations

from datasets.manifest import Manifest
from datasets.writer import sha256_of
from workers.rollout_worker import SLOTS_PER_STREAM, STREAMS_PER_INCARNATION


def committed(directory) -> dict[str, str]:
    """{shard file: sha256 of its bytes now} of the shards the manifest on disk lists."""
    return {e.file: sha256_of(directory / e.file) for e in Manifest.load(directory).shards}


def stream_of(file: str) -> int:
    return int(file.removeprefix("shard-").removesuffix(".h5")) // SLOTS_PER_STREAM


def worker_of(file: str) -> int:
    return stream_of(file) % STREAMS_PER_INCARNATION
