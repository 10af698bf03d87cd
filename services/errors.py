"""The errors of a request, and how the edges (CLI, REST, job records) word an error.

:class:`ServiceError` and its kinds (:class:`NotFound`, :class:`Invalid`, :class:`Conflict`,
:class:`Unreadable`, :class:`Forbidden`, :class:`Gone`, :class:`Busy`) are what the catalog, the sessions and the
routes raise; each kind has its HTTP status, and one handler in ``services.api.app`` turns any of
them into the response (a ``field`` makes the detail a list naming ``['body', field]``). Beside
them: one message helper, the root cause of a chain, and server paths made relative to
``CORRIDOR_HOME`` before they leave the server.
"""

from __future__ import annotations

from pathlib import Path


class ServiceError(Exception):
    """An error of the request, not of the server: a status for REST, a message for everyone, and
    the request field it concerns (``None``: the request as a whole, or a name in its path)."""

    status = 400

    def __init__(self, message: str, *, field: str | None = None):
        super().__init__(message)
        self.field = field

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class NotFound(ServiceError, KeyError):
    """No such dataset, model, job, schedule or session (a KeyError, as a missing name is in Python)."""

    status = 404


class Invalid(ServiceError, ValueError):
    """The request is not valid: 422, the detail naming where."""

    status = 422


class Forbidden(ServiceError):
    """The token may not do this to that: another token's job or schedule."""

    status = 403


class Conflict(ServiceError):
    """The request collides with what is there: a taken name."""

    status = 409


class Unreadable(Conflict):
    """A stored file of the thing asked for (a model card, a dataset's manifest or shard) cannot be
    read; the message names it relative to the home."""


class Gone(ServiceError):
    """It was there and has ended (a closed or expired session)."""

    status = 410


class Busy(ServiceError):
    """A limit is reached (the job queue, the open sessions); try again later, after
    ``retry_after`` seconds (the response's ``Retry-After``)."""

    status = 429

    def __init__(self, message: str, *, field: str | None = None, retry_after: int | None = None):
        super().__init__(message, field=field)
        self.retry_after = retry_after


def message(exc: BaseException) -> str:
    """KeyError's str() adds quotes around the message; every other error reads as it is."""
    return str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)


def root_cause(exc: BaseException) -> BaseException:
    """The first error of a chain: follows ``raise ... from exc`` and implicit chaining (unless
    suppressed with ``from None``), e.g. the ShardError under a job's RuntimeError."""
    seen = {id(exc)}
    while True:
        nxt = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)
        if nxt is None or id(nxt) in seen:
            return exc
        seen.add(id(nxt))
        exc = nxt


def describe(exc: BaseException) -> str:
    """``Type: message`` of the root cause, first line only (what a failed job records)."""
    root = root_cause(exc)
    lines = message(root).strip().splitlines()
    return f"{type(root).__name__}: {lines[0] if lines else ''}".rstrip(": ")


def relative_to_home(text: str | None, home: Path) -> str | None:
    """``text`` with every absolute path under ``home`` written relative to it (``datasets/x/...``)."""
    if not text:
        return text
    for prefix in {str(Path(home).resolve()), str(Path(home).absolute())}:
        text = text.replace(prefix.rstrip("/") + "/", "")
    return text
