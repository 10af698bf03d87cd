"""The dataset manifest: the one JSON file that says which shards belong to a dataset.

Only the coordinator writes it, always through a temporary file and an atomic rename, so a reader
sees either the old or the new manifest, never half of one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

from datasets.errors import ManifestError

MANIFEST_NAME = "manifest.json"
FORMAT_NAME = "corridor-trajectories"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
SHARD_NAME_RE = re.compile(r"^shard-[A-Za-z0-9_-]{1,64}\.h5$")


def sha256_of(path: Path, block: int = 1 << 20) -> str:
    """The SHA-256 a manifest records for a shard file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def check_shard_name(name: str) -> str:
    """Shard names are plain file names inside the dataset directory, never paths."""
    if not SHARD_NAME_RE.match(name):
        raise ValueError(f"invalid shard file name {name!r}: expected 'shard-<letters, digits, _ or ->.h5'")
    return name


@dataclasses.dataclass(frozen=True)
class ShardEntry:
    file: str  # file name inside the dataset directory
    steps: int
    episodes: int
    sha256: str
    bytes: int

    @classmethod
    def from_json(cls, obj: dict, manifest_path: Path) -> "ShardEntry":
        try:
            entry = cls(
                file=str(obj["file"]),
                steps=int(obj["steps"]),
                episodes=int(obj["episodes"]),
                sha256=str(obj["sha256"]),
                bytes=int(obj["bytes"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ManifestError(manifest_path, f"malformed shard entry {obj!r}: {exc}") from exc
        try:
            check_shard_name(entry.file)
        except ValueError as exc:
            raise ManifestError(manifest_path, str(exc)) from exc
        return entry


@dataclasses.dataclass
class Manifest:
    env: dict[str, Any]
    policy: dict[str, Any]
    seeds: dict[str, Any]
    codec: dict[str, Any]
    created: str
    shards: list[ShardEntry] = dataclasses.field(default_factory=list)
    format_version: int = FORMAT_VERSION
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def total_steps(self) -> int:
        return sum(s.steps for s in self.shards)

    @property
    def total_episodes(self) -> int:
        return sum(s.episodes for s in self.shards)

    def to_json(self) -> dict:
        return {
            "format": FORMAT_NAME,
            "format_version": self.format_version,
            "created": self.created,
            "env": self.env,
            "policy": self.policy,
            "seeds": self.seeds,
            "codec": self.codec,
            "extra": self.extra,
            "shards": [dataclasses.asdict(s) for s in self.shards],
        }

    def sha256(self) -> str:
        """Content hash: canonical JSON of everything but the creation time, shards in name order
        (workers commit in whatever order they finish), so one recipe played again (same policy,
        seeds, workers, steps) gives the same hash."""
        content = {k: v for k, v in self.to_json().items() if k != "created"}
        content["shards"] = sorted(content["shards"], key=lambda s: s["file"])
        return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    def save(self, directory: Path) -> None:
        path = Path(directory) / MANIFEST_NAME
        tmp = path.with_name(f".{MANIFEST_NAME}.{os.getpid()}.tmp")
        with open(tmp, "w") as f:
            json.dump(self.to_json(), f, indent=2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    @classmethod
    def load(cls, directory: Path) -> "Manifest":
        path = Path(directory) / MANIFEST_NAME
        if not path.is_file():
            raise ManifestError(path, "no manifest: not a corridor dataset directory (or it was never committed)")
        try:
            obj = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ManifestError(path, f"unreadable manifest: {exc}") from exc
        if not isinstance(obj, dict) or obj.get("format") != FORMAT_NAME:
            raise ManifestError(path, f"not a {FORMAT_NAME} manifest (format={obj.get('format') if isinstance(obj, dict) else None!r})")
        version = obj.get("format_version")
        if version not in SUPPORTED_VERSIONS:
            raise ManifestError(
                path, f"unknown format version {version!r}; this corridor reads versions {list(SUPPORTED_VERSIONS)}"
            )
        if "shards" not in obj:  # every manifest lists its shards, none as []: one without the list is damaged, not empty
            raise ManifestError(path, "malformed manifest: missing field 'shards'")
        listed = obj["shards"]
        if not isinstance(listed, list):
            raise ManifestError(path, f"malformed manifest: 'shards' must be a list of shard entries, got {type(listed).__name__}")
        shards = [ShardEntry.from_json(s, path) for s in listed]
        seen: set[str] = set()
        for s in shards:
            if s.file in seen:
                raise ManifestError(path, f"shard {s.file} is listed twice")
            seen.add(s.file)
        try:
            return cls(
                env=dict(obj["env"]),
                policy=dict(obj["policy"]),
                seeds=dict(obj["seeds"]),
                codec=dict(obj["codec"]),
                created=str(obj["created"]),
                shards=shards,
                format_version=int(version),
                extra=dict(obj.get("extra", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ManifestError(path, f"malformed manifest: missing or bad field {exc}") from exc
