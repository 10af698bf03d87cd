"""The one pattern for the names users give things (datasets, models, exported policies, runs):
checked before any path is built from a name, so a name is never a path."""

from __future__ import annotations

import re

NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"  # (JSON-schema form, for pydantic; Python checks use NAME_RE.fullmatch)
NAME_RE = re.compile(NAME_PATTERN[1:-1])
NAME_RULE = "1-64 lower-case letters, digits, '_' or '-', starting with a letter or digit"


def check_name(kind: str, name: str) -> str:
    """``name`` if it is a valid name of a ``kind`` (dataset, model, policy); ValueError saying the rule otherwise."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ValueError(f"invalid {kind} name {name!r}: {NAME_RULE}")
    return name
