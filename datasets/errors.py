"""Domain errors of the dataset format. Each names the file it is about."""

from __future__ import annotations

from pathlib import Path


class DatasetError(Exception):
    """Base class: something is wrong with a dataset on disk or with how it is used."""


class ManifestError(DatasetError):
    """The manifest is missing, unreadable, of an unknown version or inconsistent."""

    def __init__(self, path: Path | str, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class ShardError(DatasetError):
    """A shard file is missing, truncated, tampered with or does not follow the schema."""

    def __init__(self, path: Path | str, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")
