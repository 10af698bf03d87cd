"""Domain errors of the dataset format. Each names the file it is about."""

from __future__ import annotations

from pathlib import Path


class DatasetError(Exception):
    """Base class: something is wrong with a dataset on disk or with how it is used."""


class _FileError(DatasetError):
    """An error about one file: ``path: reason``. Picklable (``__reduce__``), so a Ray task or a
    worker process that raises it hands the caller the same error, not Ray's "failed to deserialize"."""

    def __init__(self, path: Path | str, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):
        return type(self), (self.path, self.reason)


class ManifestError(_FileError):
    """The manifest is missing, unreadable, of an unknown version or inconsistent."""


class DatasetExists(_FileError):
    """A new dataset was to be written where one is already (a bad output path, not a damaged dataset)."""


class ShardError(_FileError):
    """A shard file is missing, truncated, tampered with or does not follow the schema."""
