"""``corridor dataset info | verify | actions | export``: look at a trajectory dataset, check it, read its
action structure, write it in Minari's layout."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

from services.cli.options import DatasetDir, fail
from training.action_structure import AFFINITIES

Affinity = Literal[AFFINITIES]  # type: ignore[valid-type]

app = typer.Typer(help="Inspect, verify and export trajectory datasets.", no_args_is_help=True)


class ExportFormat(str, Enum):
    minari = "minari"


@app.command("info")
def dataset_info(
    directory: DatasetDir,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of text")] = False,
) -> None:
    """Episodes, steps, return statistics, size on disk, compression and provenance of the readable
    shards; exit 1 if a shard could not be read (named as SKIPPED)."""
    # lazy
    from datasets import DatasetError, TrajectoryDataset

    try:
        with TrajectoryDataset.open(directory, strict=False) as ds:
            summary = ds.summary()
    except DatasetError as exc:
        fail(str(exc))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        if summary["skipped_shards"]:
            raise typer.Exit(1)  # a damaged dataset: the summary is of the shards that could be read
        return
    r, ln = summary["return"], summary["length"]
    lines = [
        f"dataset      {summary['path']}",
        f"episodes     {summary['episodes']}    steps {summary['steps']}    shards {summary['shards']}",
    ]
    if r:
        lines.append(
            f"return       mean {r['mean']:.3f}  std {r['std']:.3f}  min {r['min']:.3f}  max {r['max']:.3f}  "
            f"p5/p25/p50/p75/p95 {r['p5']:.2f}/{r['p25']:.2f}/{r['p50']:.2f}/{r['p75']:.2f}/{r['p95']:.2f}"
        )
        lines.append(f"length       mean {ln['mean']:.1f}  min {ln['min']:.0f}  max {ln['max']:.0f}")
    for eps, st in summary["return_by_epsilon"].items():
        lines.append(f"  epsilon {eps:<5s} {st['episodes']:5d} episodes {st['steps']:7d} steps  return mean {st['mean']:.2f}  "
                     f"std {st['std']:.2f}  p5/p50/p95 {st['p5']:.2f}/{st['p50']:.2f}/{st['p95']:.2f}")
    ratio = summary["compression_ratio"]
    lines.append(
        f"on disk      {summary['bytes_on_disk'] / 1e6:.1f} MB  (raw {summary['raw_bytes'] / 1e6:.1f} MB, "
        f"ratio {ratio:.2f}x, codec {summary['codec']['name']})" if ratio else "on disk      0 MB"
    )
    prov = summary["provenance"]
    lines.append(f"policy       {prov['policy'].get('id')}  sha256 {prov['policy'].get('sha256')}")
    lines.append(f"env          {prov['env'].get('id')}  versions {prov['env'].get('versions')}")
    lines.append(f"seeds        {prov['seeds']}")
    lines.append(f"created      {prov['created']}")
    for skipped in summary["skipped_shards"]:
        lines.append(f"SKIPPED      {skipped}")
    typer.echo("\n".join(lines))
    if summary["skipped_shards"]:
        raise typer.Exit(1)


@app.command("verify")
def dataset_verify(
    directory: DatasetDir,
    checksums: Annotated[bool, typer.Option(help="check every shard's SHA-256")] = True,
) -> None:
    """Check checksums, schema and episode boundaries; exit 1 naming each bad file. Files beside the
    dataset (leftover temporary files, unlisted shards) are named as notes."""
    # lazy
    from datasets import verify_dataset

    report = verify_dataset(directory, checksums=checksums)
    for file, what in report.notes:
        typer.secho(f"NOTE {file}: {what}", fg=typer.colors.YELLOW, err=True)
    if report.ok:
        typer.echo(f"OK: {report.shards_checked} shards, {report.episodes} episodes, {report.steps} steps")
        return
    for file, reason in report.problems:
        typer.secho(f"BAD {file}: {reason}", fg=typer.colors.RED, err=True)
    raise typer.Exit(1)


@app.command("actions")
def dataset_actions(
    directory: DatasetDir,
    as_json: Annotated[bool, typer.Option("--json", help="print the whole analysis as JSON instead of text")] = False,
    out: Annotated[Optional[Path], typer.Option(help="also write actions.json and the figures (PNG) to this folder")] = None,
    quantile: Annotated[float, typer.Option(help="successful episodes: return at or above this quantile")] = 0.75,
    affinity: Annotated[Affinity, typer.Option(help="value affinity for the spectral clustering")] = "ppmi",
) -> None:
    """Which sub-action values are taken together: marginals, co-occurrence, NMI, spectral clusters, and the groups `--groups auto` takes."""
    # lazy
    from datasets import DatasetError, TrajectoryDataset
    from training.action_structure import StructureSettings, analyse, write_report
    from training.config import format_groups

    try:
        settings = StructureSettings(quantile=quantile, affinity=affinity)  # typer has checked --affinity's choices
    except ValueError as exc:
        fail(f"--quantile: {exc}", 2)
    try:
        with TrajectoryDataset.open(directory) as ds:
            if ds.num_episodes == 0:
                fail(f"{directory}: the dataset holds no episodes: no actions to analyse", 2)
            result = analyse(ds, settings)
    except DatasetError as exc:
        fail(str(exc))
    if out is not None:
        try:
            write_report(result, out)
        except OSError as exc:  # a file there, or a place this process cannot write
            fail(f"{out}: cannot write the report there ({exc.strerror or exc})", 2)
    if as_json:
        typer.echo(json.dumps(result, indent=1))
        return
    dims = result["dimensions"]
    lines = [f"dataset      {result['dataset']}  ({result['episodes']} episodes, {result['steps']} steps)"]
    for name, sub in result["subsets"].items():
        spectral = sub["spectral"]
        nmi = sub["nmi"]
        pairs = sorted(((nmi[a][b], f"{dims[a]}-{dims[b]}") for a in range(4) for b in range(a + 1, 4)), reverse=True)
        lines.append(f"{name}: {sub['episodes']} episodes, {sub['steps']} steps"
                     + (f", return >= {sub['return_threshold']:.2f}" if "return_threshold" in sub else ""))
        lines.append("  NMI        " + "  ".join(f"{pair} {v:.3f}" for v, pair in pairs))
        lines.append(f"  spectral   k = {spectral['k']}" + (f" (eigengap {spectral['eigengap']:.3f})" if spectral["eigengap"] else "")
                     + (f", isolated {', '.join(spectral['isolated'])}" if spectral["isolated"] else ""))
        for c in spectral["clusters"]:
            lines.append(f"    silhouette {c['silhouette']:5.2f} {'kept   ' if c['kept'] else 'dropped'} {' '.join(c['values'])}")
        lines.append(f"  groups     {format_groups(sub['groups'])}")
    lines.append(f"auto groups  {format_groups(result['groups'])}  (from the {result['groups_from']} episodes)")
    if out is not None:
        lines.append(f"wrote        {out}")
    typer.echo("\n".join(lines))


@app.command("export")
def dataset_export(
    directory: Annotated[Path, typer.Argument(help="dataset directory to export")],
    out: Annotated[Path, typer.Option(help="root folder of exported datasets (MINARI_DATASETS_PATH)")],
    dataset_id: Annotated[str, typer.Option(help="Minari id, e.g. corridor/deadly-corridor-random-v0")],
    format: Annotated[ExportFormat, typer.Option(help="export format")] = ExportFormat.minari,
    verify_checksums: Annotated[bool, typer.Option(help="check every shard's SHA-256 against the manifest before exporting")] = True,
) -> None:
    """Write the dataset in another library's format (Minari's HDF5 layout)."""
    # lazy
    from datasets import DatasetError, DatasetExists, TrajectoryDataset
    from datasets.minari_export import export_minari, minari_data_dir
    from workers.env import gym_env_spec

    if out.exists() and not out.is_dir():
        fail(f"--out {out}: is a file; give the root folder of exported datasets", 2)
    try:
        minari_data_dir(out, dataset_id)  # before the dataset is read (and its checksums computed)
    except ValueError as exc:
        fail(f"--dataset-id: {exc}", 2)
    except DatasetExists as exc:
        fail(str(exc), 2)
    spec = gym_env_spec()
    try:
        with TrajectoryDataset.open(directory, verify_checksums=verify_checksums) as ds:
            if ds.manifest.env.get("id") != spec["id"]:
                fail(f"{directory}: made in env {ds.manifest.env.get('id')!r}; this corridor exports {spec['id']!r} only", 2)
            try:
                path = export_minari(ds, out, dataset_id, env_spec=json.dumps(spec))
            except OSError as exc:  # a file where a folder is to be, or a place this process cannot write
                where = f": {exc.filename}" if exc.filename else ""
                fail(f"--out {out}: cannot write the export there ({exc.strerror or exc}{where})", 2)
    except DatasetExists as exc:  # appeared while the dataset was being read
        fail(str(exc), 2)
    except DatasetError as exc:
        fail(str(exc))
    typer.echo(f"exported to {path}  (load with MINARI_DATASETS_PATH={out} minari.load_dataset({dataset_id!r}))")
