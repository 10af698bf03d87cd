"""``corridor models import``: a run trained with ``corridor train`` becomes a server model."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from services.cli.options import Home, fail

app = typer.Typer(help="Decision Transformer models the server knows.", no_args_is_help=True)


@app.command("import")
def models_import(
    run: Annotated[Path, typer.Argument(help="a training run directory (model.pt, data.json, metrics.json)")],
    name: Annotated[str, typer.Option(help="model name on the server")],
    home: Home = None,
) -> None:
    """Register a run trained with `corridor train` as a server model (copies its weights)."""
    # lazy
    from services.catalog import Catalog
    from services.settings import load_settings

    try:
        catalog = Catalog(home if home is not None else load_settings().home)
        # the home is this command's to check: the server's catalogs live in homes the server made
        in_the_way = next((p for p in (catalog.home, catalog.models_dir) if p.exists() and not p.is_dir()), None)
        if in_the_way is not None:
            where = "--home" if home is not None else "CORRIDOR_HOME"
            fail(f"{where} {catalog.home}: cannot hold models, {in_the_way} is a file, not a directory", 2)
        cfg = catalog.import_run(run, name)
    except ValueError as exc:
        fail(str(exc), 2)
    typer.echo(f"model {name} ({cfg.model.variant}/{cfg.model.pe}) -> {catalog.models_dir / name}")
