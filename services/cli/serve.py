"""``corridor serve``: the REST API under uvicorn (one worker)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from services.cli.options import Home, fail

app = typer.Typer()


@app.command("serve")
def serve(
    host: Annotated[Optional[str], typer.Option(help="address to bind (default 127.0.0.1; CORRIDOR_HOST)")] = None,
    port: Annotated[Optional[int], typer.Option(help="port (default 8000; CORRIDOR_PORT)")] = None,
    home: Home = None,
    ray_address: Annotated[Optional[str], typer.Option(help="Ray cluster to join (CORRIDOR_RAY_ADDRESS); default embedded")] = None,
) -> None:
    """Start the REST API (uvicorn, one worker): jobs, schedules, inference sessions."""
    # lazy
    import uvicorn

    # lazy
    from services.api import create_app
    from services.settings import load_settings

    overrides = {k: v for k, v in dict(host=host, port=port, home=home, ray_address=ray_address).items() if v is not None}
    try:
        settings = load_settings(**overrides)
        settings.database_path()
        if settings.ray_address:
            from workers.rollout import check_ray_address  # lazy

            check_ray_address(settings.ray_address)
    except (ValueError, ConnectionError) as exc:
        fail(str(exc), 2)
    settings, token = settings.with_generated_token()
    if token:
        typer.echo(f"no CORRIDOR_TOKENS set: generated a write token for this run:\n  export CORRIDOR_TOKEN={token}", err=True)
    app_ = create_app(settings)
    # session streams: a message at most max_body_bytes, as a request body; no per-message deflate (clients offer it by
    # default, and inflating each 27 KB frame on the event loop cost ~2 ms of a 7 ms stream step, measured)
    uvicorn.run(app_, host=settings.host, port=settings.port, workers=1, log_level="info", timeout_graceful_shutdown=10,
                ws_max_size=settings.max_body_bytes, ws_per_message_deflate=False)
