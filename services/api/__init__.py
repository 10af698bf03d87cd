"""The corridor REST API (FastAPI), versioned under ``/v1``; OpenAPI docs at ``/docs``.

``create_app(settings)`` builds everything from one ``Settings``: the SQLite store, the catalog
of datasets and models, the Ray-backed job manager, the evaluation scheduler and the inference
sessions. Routes validate at the edge (pydantic models, name patterns, registry look-ups) and
turn every known bad input into a 4xx that names the field and what is expected.

Scopes: a ``read`` token may GET and run inference (sessions, /v1/act); a ``write`` token may
also submit and cancel jobs and manage schedules. /healthz, /readyz and /metrics are open.

Layout: ``app`` (the factory, lifespan, middleware), ``deps`` (dependencies and shared helpers),
``schemas`` (request models) and ``routes`` (one ``APIRouter`` per resource).
"""

from services.api.app import create_app

__all__ = ["create_app"]
