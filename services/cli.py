"""The ``corridor`` command line. Each subcommand builds a frozen config and calls ``run``.

Imports of the heavy parts stay inside the commands that use them, each such block marked
``# lazy``: ``datasets`` (h5py, 0.35 s), ``workers`` and ``training`` (torch, 2.5 s), the server
(FastAPI, 1 s) and its settings. So ``corridor --help`` or a mistyped option answers in 0.3 s, not
3 s. Everything cheap is imported here, at the top.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer
from tqdm import tqdm

from experiments.recipes import RECIPES
from services.errors import message

app = typer.Typer(help="corridor: data generation and offline training for ViZDoom Deadly Corridor.", no_args_is_help=True)
dataset_app = typer.Typer(help="Inspect, verify and export trajectory datasets.", no_args_is_help=True)
appo_app = typer.Typer(help="Train the APPO expert with Sample Factory.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
app.add_typer(appo_app, name="appo")
models_app = typer.Typer(help="Decision Transformer models the server knows.", no_args_is_help=True)
app.add_typer(models_app, name="models")
attention_app = typer.Typer(help="Look inside a Decision Transformer: value contributions, attention rollout, heatmaps.",
                            invoke_without_command=True)
app.add_typer(attention_app, name="attention")
experiment_app = typer.Typer(help="The Table 6.3 study: data regimes, runs, report (experiments/regimes.toml).", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")


class Codec(str, Enum):
    zstd = "zstd"
    lz4 = "lz4"
    gzip = "gzip"
    none = "none"


class ExportFormat(str, Enum):
    minari = "minari"


def _floats(text: str | None, flag: str) -> tuple[float, ...]:
    if not text:
        return ()
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} takes comma-separated numbers, got {text!r}") from None


def _fail(message: str, code: int = 1) -> None:
    typer.secho(message, fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


@dataset_app.command("info")
def dataset_info(
    directory: Annotated[Path, typer.Argument(help="dataset directory (holds manifest.json)")],
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of text")] = False,
) -> None:
    """Episodes, steps, return statistics, size on disk, compression and provenance."""
    # lazy
    from datasets import DatasetError, TrajectoryDataset

    try:
        with TrajectoryDataset.open(directory, strict=False) as ds:
            summary = ds.summary()
    except DatasetError as exc:
        _fail(str(exc))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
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


@dataset_app.command("verify")
def dataset_verify(
    directory: Annotated[Path, typer.Argument(help="dataset directory (holds manifest.json)")],
    checksums: Annotated[bool, typer.Option(help="check every shard's SHA-256")] = True,
) -> None:
    """Check checksums, schema and episode boundaries; exit 1 naming each bad file."""
    # lazy
    from datasets import verify_dataset

    report = verify_dataset(directory, checksums=checksums)
    if report.ok:
        typer.echo(f"OK: {report.shards_checked} shards, {report.episodes} episodes, {report.steps} steps")
        return
    for file, reason in report.problems:
        typer.secho(f"BAD {file}: {reason}", fg=typer.colors.RED, err=True)
    raise typer.Exit(1)


@dataset_app.command("export")
def dataset_export(
    directory: Annotated[Path, typer.Argument(help="dataset directory to export")],
    out: Annotated[Path, typer.Option(help="root folder of exported datasets (MINARI_DATASETS_PATH)")],
    dataset_id: Annotated[str, typer.Option(help="Minari id, e.g. corridor/deadly-corridor-random-v0")],
    format: Annotated[ExportFormat, typer.Option(help="export format")] = ExportFormat.minari,
) -> None:
    """Write the dataset in another library's format (Minari's HDF5 layout)."""
    # lazy
    from datasets import DatasetError, TrajectoryDataset
    from datasets.minari_export import export_minari
    from workers.env import gym_env_spec

    try:
        with TrajectoryDataset.open(directory) as ds:
            if ds.manifest.env.get("id") != gym_env_spec()["id"]:
                _fail(f"{directory}: made in env {ds.manifest.env.get('id')!r}; this corridor exports {gym_env_spec()['id']!r} only")
            path = export_minari(ds, out, dataset_id, env_spec=json.dumps(gym_env_spec()))
    except DatasetError as exc:
        _fail(str(exc))
    typer.echo(f"exported to {path}  (load with MINARI_DATASETS_PATH={out} minari.load_dataset({dataset_id!r}))")


@app.command("rollout")
def rollout(
    out: Annotated[Path, typer.Option(help="dataset directory to create")],
    steps: Annotated[int, typer.Option(help="stop once this many steps of whole episodes are committed")],
    policy: Annotated[str, typer.Option(help="'random' or an exported policy name (see `corridor policies`)")] = "random",
    workers: Annotated[int, typer.Option(help="Ray rollout actors (0: one worker in this process, no Ray)")] = 2,
    envs_per_worker: Annotated[int, typer.Option(help="environments per worker, batched inference")] = 4,
    seed: Annotated[int, typer.Option(help="job seed (fixes every episode)")] = 0,
    greedy: Annotated[bool, typer.Option(help="argmax sub-actions instead of sampling")] = False,
    temperature: Annotated[float, typer.Option(help="sampling temperature (logits / T)")] = 1.0,
    epsilon: Annotated[float, typer.Option(help="probability of replacing each sub-action by a random one")] = 0.0,
    episode_epsilons: Annotated[Optional[str], typer.Option(help="per-episode epsilon drawn from these, e.g. 0,0.25,0.5,1")] = None,
    codec: Annotated[Codec, typer.Option(help="observation compression")] = Codec.zstd,
    shard_steps: Annotated[int, typer.Option(help="steps per shard file")] = 20_000,
    address: Annotated[Optional[str], typer.Option(help="join this Ray cluster instead of starting a local one")] = None,
    registry: Annotated[Optional[Path], typer.Option(help="policy registry directory")] = None,
) -> None:
    """Play whole episodes with a policy on Ray actors and write them into a sharded dataset."""
    # lazy
    from datasets import DatasetError
    from workers.appo_policy import ActionMixing
    from workers.policy_registry import PolicyRegistry
    from workers.rollout import RolloutConfig, run

    try:
        config = RolloutConfig(
            out=out, steps=steps, policy=policy, workers=workers, envs_per_worker=envs_per_worker, seed=seed,
            codec=codec.value, shard_steps=shard_steps, address=address,
            mixing=ActionMixing(greedy=greedy, temperature=temperature, epsilon=epsilon,
                                episode_epsilons=_floats(episode_epsilons, "--episode-epsilons")),
        )
        reg = PolicyRegistry(registry)
        if policy != "random":
            reg.card(policy)  # unknown or malformed names fail here, before any work starts
    except (ValueError, KeyError) as exc:
        _fail(message(exc), 2)
    bar = tqdm(total=steps, unit="step", dynamic_ncols=True)

    def on_progress(progress) -> None:
        bar.update(min(progress.steps_written, steps) - bar.n)
        bar.set_postfix(episodes=progress.episodes, committed=progress.steps, mean_return=f"{progress.mean_return:.2f}",
                        sps=f"{progress.steps_per_second:.0f}")

    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())  # first Ctrl-C: stop cleanly
    try:
        result = run(config, on_progress, stop, registry=reg)
    except DatasetError as exc:
        _fail(str(exc))
    finally:
        signal.signal(signal.SIGINT, previous)
        bar.close()
    if result.cancelled:
        _fail(f"interrupted: {result.episodes} whole episodes ({result.steps} steps) are committed in {out}", 130)
    typer.echo(f"wrote {result.episodes} episodes, {result.steps} steps in {result.shards} shards to {out} "
               f"(mean return {result.mean_return:.3f}, {result.restarts} worker restarts)")


@appo_app.command("train")
def appo_train(
    frames: Annotated[int, typer.Option(help="train until this many env frames (4 per agent step)")],
    out: Annotated[Path, typer.Option(help="Sample Factory train_dir")],
    resume: Annotated[bool, typer.Option(help="continue the experiment in --out")] = False,
    workers: Annotated[int, typer.Option(help="rollout worker processes")] = 2,
    envs_per_worker: Annotated[int, typer.Option(help="environments per worker (even)")] = 8,
    batch_size: Annotated[int, typer.Option(help="learner batch size")] = 1024,
    rollout: Annotated[int, typer.Option(help="rollout length")] = 32,
    save_every_sec: Annotated[int, typer.Option(help="periodic checkpoint interval")] = 120,
    device: Annotated[str, typer.Option(help="auto, cpu or gpu")] = "auto",
    seed: Annotated[Optional[int], typer.Option(help="Sample Factory seed")] = None,
) -> None:
    """Train APPO on doom_deadly_corridor with Sample Factory 2.1.1."""
    # lazy
    from workers.appo import AppoTrainConfig, train

    try:
        config = AppoTrainConfig(frames=frames, out=out, resume=resume, workers=workers,
                                 envs_per_worker=envs_per_worker, batch_size=batch_size, rollout=rollout,
                                 save_every_sec=save_every_sec, device=device, seed=seed)
        status = train(config)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        _fail(str(exc), 2)
    raise typer.Exit(status)


@appo_app.command("stop")
def appo_stop(
    out: Annotated[Path, typer.Option(help="the --out of the running training")],
    timeout: Annotated[float, typer.Option(help="seconds to wait for the final checkpoint")] = 120.0,
) -> None:
    """Stop a running training: final checkpoint, then no process left behind."""
    # lazy
    from workers.appo import stop

    try:
        clean = stop(out, timeout=timeout)
    except FileNotFoundError as exc:
        _fail(str(exc), 2)
    typer.echo("stopped (final checkpoint saved)" if clean else "killed after the timeout (no final checkpoint)")
    if not clean:
        raise typer.Exit(1)


@appo_app.command("export")
def appo_export(
    checkpoint: Annotated[Path, typer.Argument(help="Sample Factory checkpoint (.pth) inside an experiment's checkpoint_p0/")],
    name: Annotated[str, typer.Option(help="registry name (lower-case letters, digits, '_' and '-')")],
    episodes: Annotated[int, typer.Option(help="evaluation episodes for the card (>= 50 for a published card)")] = 50,
    seed: Annotated[int, typer.Option(help="evaluation seed")] = 0,
    envs: Annotated[int, typer.Option(help="environments stepped together during evaluation")] = 8,
    registry: Annotated[Optional[Path], typer.Option(help="policy registry directory")] = None,
) -> None:
    """Export a checkpoint as a policy (weights + config + card, no optimizer state) and evaluate it."""
    # lazy
    from workers.policy_registry import PolicyRegistry, export_checkpoint

    try:
        card = export_checkpoint(checkpoint, name, registry=PolicyRegistry(registry), episodes=episodes, seed=seed, num_envs=envs)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        _fail(str(exc), 2)
    ev = card["evaluation"]
    typer.echo(f"exported {name}: {card['frames_trained']:,} frames, return {ev['return_mean']:.2f} ± {ev['return_std']:.2f} "
               f"over {ev['episodes']} episodes, vest {ev['vest_rate']:.0%}, sha256 {card['sha256'][:16]}…")


@app.command("policies")
def policies(registry: Annotated[Optional[Path], typer.Option(help="policy registry directory")] = None) -> None:
    """List exported policies with their evaluation."""
    # lazy
    from workers.policy_registry import PolicyRegistry

    for card in PolicyRegistry(registry).cards():
        ev = card["evaluation"]
        typer.echo(f"{card['name']:24s} {card['frames_trained']:>12,} frames   return {ev['return_mean']:6.2f} ± {ev['return_std']:5.2f} "
                   f"({ev['episodes']} episodes)")


@app.command("train")
def train_dt(
    data: Annotated[Path, typer.Option(help="training dataset directory")],
    out: Annotated[Path, typer.Option(help="run directory (checkpoint, TensorBoard, metrics)")],
    variant: Annotated[str, typer.Option(help="baseline, mat or msat")] = "baseline",
    pe: Annotated[str, typer.Option(help="standard, none or action-fourier")] = "standard",
    preset: Annotated[str, typer.Option(help="tiny, cpu or thesis")] = "cpu",
    seed: Annotated[int, typer.Option(help="training seed")] = 0,
    resume: Annotated[bool, typer.Option(help="continue the run in --out (same config only)")] = False,
    n_layer: Annotated[Optional[int], typer.Option(help="override: transformer blocks")] = None,
    n_head: Annotated[Optional[int], typer.Option(help="override: attention heads")] = None,
    d_model: Annotated[Optional[int], typer.Option(help="override: token width")] = None,
    context_len: Annotated[Optional[int], typer.Option(help="override: K steps per window")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="override: batch size")] = None,
    learning_rate: Annotated[Optional[float], typer.Option(help="override: peak learning rate")] = None,
    warmup: Annotated[Optional[int], typer.Option(help="override: warmup length")] = None,
    warmup_unit: Annotated[Optional[str], typer.Option(help="override: warmup counted in 'steps' or 'tokens'")] = None,
    epochs: Annotated[Optional[int], typer.Option(help="override: epochs")] = None,
    max_timesteps: Annotated[Optional[int], typer.Option(help="override: dataset steps used")] = None,
    sampler_mode: Annotated[Optional[str], typer.Option(help="override: dt-atari or episode")] = None,
    device: Annotated[Optional[str], typer.Option(help="override: auto, cpu or cuda")] = None,
    bf16: Annotated[Optional[str], typer.Option(help="override: bf16 autocast, auto (native bf16 only), on or off")] = None,
    checkpoint_every: Annotated[float, typer.Option(help="seconds of wall time between checkpoints (0: epoch ends only)")] = 300.0,
    eval_episodes: Annotated[int, typer.Option(help="episodes played after each epoch (0: none)")] = 10,
    eval_envs: Annotated[int, typer.Option(help="environments stepped together in the per-epoch evaluation")] = 4,
    verify_checksums: Annotated[bool, typer.Option(help="check every shard's SHA-256 against the manifest before training")] = True,
) -> None:
    """Train a Decision Transformer (baseline, MAT or M-SAT) on a dataset."""
    # lazy
    from datasets import DatasetError, TrajectoryDataset
    from training.config import preset_config
    from training.dt_player import resolve_target_rtg
    from training.train import run

    overrides = dict(n_layer=n_layer, n_head=n_head, d_model=d_model, context_len=context_len, batch_size=batch_size,
                     learning_rate=learning_rate, warmup=warmup, warmup_unit=warmup_unit, epochs=epochs,
                     max_timesteps=max_timesteps, sampler_mode=sampler_mode, device=device, bf16=bf16)
    try:
        config = preset_config(preset, variant=variant, pe=pe, seed=seed, **overrides)
        with TrajectoryDataset.open(data, verify_checksums=verify_checksums) as dataset:
            auto_target, _ = resolve_target_rtg("auto", float(dataset.episode_returns.max()))
            evaluate_epoch = _epoch_evaluator(eval_episodes, eval_envs, auto_target, seed) if eval_episodes else None
            metrics = run(config, dataset, out, resume=resume, evaluate=evaluate_epoch,
                          checkpoint_every=checkpoint_every, handle_signals=True)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        _fail(str(exc), 2)
    except DatasetError as exc:
        _fail(str(exc))
    if metrics.get("stopped"):
        signum = getattr(signal, metrics.get("signal", "SIGINT"), signal.SIGINT)
        _fail(f"stopped by {metrics.get('signal', 'request')} at step {metrics['step']} of {metrics['total_steps']}: "
              f"checkpoint {out / 'model.pt'}; continue with the same command and --resume", 128 + int(signum))
    typer.echo(f"trained {variant}/{pe}: {metrics['step']} steps, loss {metrics['loss']:.3f}, "
               f"{metrics.get('tokens_per_second', 0):.0f} tokens/s, {metrics['precision']} ({metrics['precision_reason']}) -> {out}")


def _epoch_evaluator(episodes: int, envs: int, target: float, seed: int):
    """Per-epoch evaluation for training: play the live model (training itself never imports workers)."""
    # lazy
    from training.dt_player import DecisionTransformerPolicy
    from workers.evaluation import evaluate

    def evaluate_epoch(model, epoch: int) -> dict:
        device = str(next(model.parameters()).device)
        policy = DecisionTransformerPolicy(model, envs, target, seed=seed + epoch, policy_id=f"epoch-{epoch}", device=device)
        result = evaluate(policy, episodes, seed=seed, num_envs=envs)
        typer.echo(f"epoch {epoch}: return {result.mean:.2f} ± {result.std:.2f} over {episodes} episodes (target {target:.2f})")
        return {"return_mean": result.mean, "return_std": result.std, "vest_rate": result.vest_rate}

    return evaluate_epoch


def _decision_transformer(model: str, home: Optional[Path], registry: Optional[Path], target_rtg: str):
    """(run directory, name, target) of a Decision Transformer given as a run, its model.pt or a
    model name the server's catalog knows; exits naming the problem otherwise."""
    # lazy
    from services.policy_factory import DT, resolve

    path = Path(model)
    try:
        if path.exists() or "/" in model:
            source, facts = resolve(model, seed=0, greedy=True, target_rtg=target_rtg, registry=registry)
            name = facts.get("model", path.name)
        else:
            from services.catalog import Catalog
            from services.settings import Settings

            source, facts = Catalog(home if home is not None else Settings().home, registry).source(model, target_rtg=target_rtg)
            name = model
    except (KeyError, ValueError, FileNotFoundError) as exc:
        _fail(message(exc) + " (a model is a training run directory, its model.pt, or a model name in CORRIDOR_HOME)", 2)
    if source.kind != DT:
        _fail(f"{model!r} is {facts.get('kind', source.kind)}: it has no attention to analyse; give a Decision Transformer", 2)
    return Path(source.name), name, float(source.target_rtg)


@attention_app.callback()
def attention(
    ctx: typer.Context,
    model: Annotated[Optional[str], typer.Option(help="a training run directory, its model.pt, or a model name (CORRIDOR_HOME)")] = None,
    out: Annotated[Optional[Path], typer.Option(help="directory to write the analysis to")] = None,
    episodes: Annotated[int, typer.Option(help="seeded episodes to play and analyse")] = 2,
    seed: Annotated[int, typer.Option(help="episode seed (the same episodes as `corridor eval --seed`)")] = 0,
    target_rtg: Annotated[str, typer.Option(help="initial return-to-go, or 'auto' (the training data's best return)")] = "auto",
    heatmap_steps: Annotated[int, typer.Option(help="steps of the last context shown in the heatmaps (at most the context)")] = 4,
    home: Annotated[Optional[Path], typer.Option(help="the server's data root, for model names (default: CORRIDOR_HOME)")] = None,
    registry: Annotated[Optional[Path], typer.Option(help="policy registry directory")] = None,
) -> None:
    """Play seeded episodes and write value contributions, attention rollout and heatmaps (JSON and PNG)."""
    if ctx.invoked_subcommand is not None:
        return
    if model is None or out is None:
        _fail("give --model and --out (or the subcommand `compare`; see --help)", 2)
    # lazy
    from services.analysis import AttentionConfig
    from services.analysis import run as analyse

    run_dir, name, target = _decision_transformer(model, home, registry, target_rtg)
    try:
        summary = analyse(AttentionConfig(run_dir, name, out, target, episodes=episodes, seed=seed, heatmap_steps=heatmap_steps))
    except (ValueError, FileExistsError) as exc:
        _fail(message(exc), 2)
    for ep in summary["episodes"]:
        typer.echo(f"episode {ep['episode']}: return {ep['return']:.2f}, {ep['length']} steps, {ep['outcome']}")
    rollout = dict(zip(summary["types"], summary["rollout"]["values"]))
    typer.echo(f"{name} ({summary['variant']}/{summary['pe']}), rollout by token type: "
               + ", ".join(f"{k} {v:.2f}" for k, v in rollout.items()) + f" -> {out}")


@attention_app.command("compare")
def attention_compare(
    analyses: Annotated[list[Path], typer.Argument(help="analysis directories written by `corridor attention --out`")],
    out: Annotated[Path, typer.Option(help="directory for the side-by-side figures")],
) -> None:
    """Baseline, MAT and M-SAT side by side: one figure per measure (action tokens summed)."""
    # lazy
    from services.analysis import compare

    try:
        result = compare(analyses, out)
    except FileNotFoundError as exc:
        _fail(str(exc), 2)
    typer.echo(f"compared {', '.join(result['models'])} -> {out}")


@app.command("eval")
def eval_cmd(
    model: Annotated[str, typer.Option(help="a training run directory, 'random', or an exported APPO policy name")],
    episodes: Annotated[int, typer.Option(help="episodes to play")] = 100,
    target_rtg: Annotated[str, typer.Option(help="initial return-to-go, or 'auto' (the training data's best return)")] = "auto",
    seed: Annotated[int, typer.Option(help="evaluation seed (fixes every episode's engine seed)")] = 0,
    workers: Annotated[int, typer.Option(help="processes playing episodes in parallel (up to the core count)")] = 1,
    envs: Annotated[int, typer.Option(help="environments stepped together per process")] = 8,
    greedy: Annotated[bool, typer.Option(help="argmax sub-actions instead of sampling")] = False,
    out: Annotated[Optional[Path], typer.Option(help="write the JSON result here too")] = None,
    registry: Annotated[Optional[Path], typer.Option(help="policy registry directory")] = None,
    summary: Annotated[bool, typer.Option(help="print one line instead of the JSON")] = False,
    record: Annotated[int, typer.Option(help="keep the first K episodes as videos (step, sub-actions, running return)")] = 0,
    record_to: Annotated[Path, typer.Option(help="directory for the videos of --record")] = Path("replays"),
) -> None:
    """Play a Decision Transformer, the APPO expert or the random policy in the real environment (JSON result)."""
    # lazy
    from services.policy_factory import resolve
    from workers.evaluation import evaluate_parallel

    if not 0 <= record <= episodes:
        _fail(f"--record must be between 0 and the {episodes} episodes, got {record}", 2)
    try:
        source, extra = resolve(model, seed=seed, greedy=greedy, target_rtg=target_rtg, registry=registry)
        result = evaluate_parallel(source, episodes, seed=seed, workers=min(workers, os.cpu_count() or 1), num_envs=envs,
                                   record=record)
    except (ValueError, KeyError) as exc:
        _fail(message(exc) + " (a model is a training run directory, 'random' or an exported policy name)", 2)
    if record:
        from services.replay import write_recordings  # lazy

        extra["recordings"] = [str(record_to / name) for name in write_recordings(result.recordings, record_to)]
    text = json.dumps({**result.to_json(), **extra, "greedy": greedy}, indent=2)
    if out is not None:
        out.write_text(text)
    if summary:
        typer.echo(f"{result.policy_id:28s} return {result.mean:6.2f} ± {result.std:5.2f} over {result.episodes} episodes, "
                   f"vest reached {result.vest_rate:.0%}")
    else:
        typer.echo(text)


@experiment_app.command("data")
def experiment_data(
    regime: Annotated[str, typer.Argument(help="a regime of experiments/regimes.toml: expert, mixed, small")],
    out: Annotated[Path, typer.Option(help="dataset directory to create")],
    address: Annotated[Optional[str], typer.Option(help="join this Ray cluster instead of starting a local one")] = None,
    registry: Annotated[Optional[Path], typer.Option(help="policy registry directory")] = None,
    recipes: Annotated[Optional[Path], typer.Option(help="recipe file (default experiments/regimes.toml)")] = None,
) -> None:
    """Make a regime's dataset with one command; its manifest records the recipe (same recipe, same manifest hash)."""
    # lazy
    from datasets import DatasetError, TrajectoryDataset
    from experiments.recipes import regime as find_regime
    from workers.appo_policy import ActionMixing
    from workers.policy_registry import PolicyRegistry
    from workers.rollout import RolloutConfig, run

    try:
        r = find_regime(regime, recipes or RECIPES)
        config = RolloutConfig(out=out, steps=r.steps, policy=r.policy, workers=r.workers, envs_per_worker=r.envs_per_worker,
                               seed=r.seed, address=address, mixing=ActionMixing(episode_epsilons=r.episode_epsilons),
                               recipe=r.recipe())
        reg = PolicyRegistry(registry)
        if r.policy != "random":
            reg.card(r.policy)
        result = run(config, registry=reg)
        with TrajectoryDataset.open(out) as ds:
            digest = ds.manifest.sha256()
    except (ValueError, KeyError) as exc:
        _fail(message(exc), 2)
    except DatasetError as exc:
        _fail(str(exc))
    typer.echo(f"regime {regime}: {result.episodes} episodes, {result.steps} steps -> {out} (manifest sha256 {digest})")


def _runner_config(name: str, data: Optional[Path], runs: Optional[Path], results: Path, recipes: Optional[Path], **kw):
    # lazy
    from experiments.recipes import experiment as find_experiment
    from experiments.runner import RunnerConfig

    plan = find_experiment(name, recipes or RECIPES)
    return RunnerConfig(plan=plan, data=data, runs_dir=runs or Path("runs") / "experiments" / name,
                        results_dir=results / name, **kw)


@experiment_app.command("run")
def experiment_run(
    name: Annotated[str, typer.Argument(help="an experiment of experiments/regimes.toml: expert, mixed, thesis-optim, small")],
    data: Annotated[Path, typer.Option(help="the regime's dataset (`corridor experiment data REGIME`)")],
    results: Annotated[Path, typer.Option(help="results root: one JSON per run under <results>/<name>/runs/")] = Path("results"),
    runs: Annotated[Optional[Path], typer.Option(help="checkpoints (default runs/experiments/<name>; not committed)")] = None,
    preset: Annotated[str, typer.Option(help="tiny, cpu or thesis")] = "cpu",
    episodes: Annotated[int, typer.Option(help="paired evaluation episodes per run and target")] = 100,
    eval_workers: Annotated[int, typer.Option(help="processes playing evaluation episodes")] = 2,
    envs: Annotated[int, typer.Option(help="environments stepped together per evaluation process")] = 8,
    teacher: Annotated[Optional[str], typer.Option(help="exported APPO policy for the teacher row ('' for none)")] = "deadly-corridor-appo",
    registry: Annotated[Optional[Path], typer.Option(help="policy registry directory (for --teacher)")] = None,
    max_seeds: Annotated[Optional[int], typer.Option(help="run at most this many seeds now")] = None,
    checkpoint_every: Annotated[float, typer.Option(help="seconds between training checkpoints")] = 300.0,
    recipes: Annotated[Optional[Path], typer.Option(help="recipe file (default experiments/regimes.toml)")] = None,
) -> None:
    """Train and evaluate every run of an experiment (resumable: stopped runs continue, finished ones are kept), then report."""
    # lazy
    from datasets import DatasetError
    from experiments.recipes import experiments
    from experiments.report import write_index
    from experiments.runner import run

    try:
        config = _runner_config(name, data, runs, results, recipes, preset=preset, episodes=episodes, eval_workers=eval_workers,
                                envs=envs, teacher=teacher or None, registry=registry, max_seeds=max_seeds,
                                checkpoint_every=checkpoint_every)
        run(config, on_event=lambda msg: typer.echo(msg))
        write_index(results, experiments(recipes or RECIPES))
    except (ValueError, KeyError) as exc:
        _fail(message(exc), 2)
    except DatasetError as exc:
        _fail(str(exc))
    typer.echo((results / name / "report.md").read_text())


@experiment_app.command("report")
def experiment_report(
    results: Annotated[Path, typer.Option(help="results root holding <experiment>/runs/*.json")] = Path("results"),
    recipes: Annotated[Optional[Path], typer.Option(help="recipe file (default experiments/regimes.toml)")] = None,
) -> None:
    """Rebuild every experiment's report and results/README.md from the committed result files alone."""
    # lazy
    from experiments.recipes import experiments
    from experiments.report import write_index

    try:
        index = write_index(results, experiments(recipes or RECIPES))
    except (ValueError, KeyError) as exc:
        _fail(message(exc), 2)
    typer.echo(index.read_text())


@app.command("serve")
def serve(
    host: Annotated[Optional[str], typer.Option(help="address to bind (default 127.0.0.1; CORRIDOR_HOST)")] = None,
    port: Annotated[Optional[int], typer.Option(help="port (default 8000; CORRIDOR_PORT)")] = None,
    home: Annotated[Optional[Path], typer.Option(help="data root: datasets/, models/, the database (CORRIDOR_HOME)")] = None,
    ray_address: Annotated[Optional[str], typer.Option(help="Ray cluster to join (CORRIDOR_RAY_ADDRESS); default embedded")] = None,
) -> None:
    """Start the REST API (uvicorn, one worker): jobs, schedules, inference sessions."""
    # lazy
    import uvicorn
    from pydantic import ValidationError

    # lazy
    from services.api import create_app
    from services.settings import Settings

    overrides = {k: v for k, v in dict(host=host, port=port, home=home, ray_address=ray_address).items() if v is not None}
    try:
        settings = Settings(**overrides)
        settings.database_path()
    except (ValidationError, ValueError) as exc:
        _fail(f"bad settings: {exc}", 2)
    settings, token = settings.with_generated_token()
    if token:
        typer.echo(f"no CORRIDOR_TOKENS set: generated a write token for this run:\n  export CORRIDOR_TOKEN={token}", err=True)
    app_ = create_app(settings)
    uvicorn.run(app_, host=settings.host, port=settings.port, workers=1, log_level="info", timeout_graceful_shutdown=10)


@models_app.command("import")
def models_import(
    run: Annotated[Path, typer.Argument(help="a training run directory (model.pt, data.json, metrics.json)")],
    name: Annotated[str, typer.Option(help="model name on the server")],
    home: Annotated[Optional[Path], typer.Option(help="the server's data root (default: CORRIDOR_HOME or ./var)")] = None,
) -> None:
    """Register a run trained with `corridor train` as a server model (copies its weights)."""
    # lazy
    from services.catalog import Catalog
    from services.settings import Settings

    catalog = Catalog(home if home is not None else Settings().home)
    try:
        cfg = catalog.import_run(run, name)
    except ValueError as exc:
        _fail(str(exc), 2)
    typer.echo(f"model {name} ({cfg.model.variant}/{cfg.model.pe}) -> {catalog.models_dir / name}")


@app.command("play")
def play(
    model: Annotated[str, typer.Option(help="a model the server lists at /v1/models")],
    url: Annotated[str, typer.Option(help="the server")] = "http://127.0.0.1:8000",
    token: Annotated[Optional[str], typer.Option(help="bearer token (read scope); default $CORRIDOR_TOKEN", envvar="CORRIDOR_TOKEN")] = None,
    episodes: Annotated[int, typer.Option(help="episodes to play")] = 1,
    seed: Annotated[int, typer.Option(help="engine seed of the first episode")] = 0,
    target_rtg: Annotated[str, typer.Option(help="initial return-to-go, or 'auto'")] = "auto",
    wait: Annotated[float, typer.Option(help="seconds to wait for the server to be ready")] = 0.0,
) -> None:
    """Play episodes here against a server: the environment runs locally, actions come from a session."""
    # lazy
    import httpx

    # lazy
    from workers.env import DeadlyCorridorEnv

    logging.getLogger("httpx").setLevel(logging.WARNING)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    deadline = time.time() + wait
    with httpx.Client(base_url=url, headers=headers, timeout=60) as client:
        while True:
            try:
                if client.get("/readyz").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.time() > deadline:
                _fail(f"no ready server at {url} (start one with `corridor serve`)")
            time.sleep(0.5)
        env = DeadlyCorridorEnv()
        for k in range(episodes):
            r = client.post("/v1/sessions", json={"model": model, "target_rtg": "auto" if target_rtg == "auto" else float(target_rtg)})
            if r.status_code != 201:
                _fail(f"{r.status_code}: {r.text[:500]}")
            sid = r.json()["id"]
            obs, _ = env.reset(seed=seed + k)
            total, reward, steps, done, info = 0.0, 0.0, 0, False, {}
            t0 = time.perf_counter()
            while not done:
                step = client.post(f"/v1/sessions/{sid}/step", params={"reward": reward}, content=obs.tobytes(),
                                   headers={"content-type": "application/octet-stream"})
                if step.status_code != 200:
                    client.delete(f"/v1/sessions/{sid}")
                    _fail(f"step {steps}: {step.status_code}: {step.text[:500]}")
                obs, reward, term, trunc, info = env.step(step.json()["sub_actions"])
                total += reward
                steps += 1
                done = term or trunc
            client.delete(f"/v1/sessions/{sid}")
            ms = (time.perf_counter() - t0) * 1000 / steps
            typer.echo(f"episode {k} (seed {seed + k}): return {total:.2f}, {steps} steps, {info.get('outcome', '?')}, "
                       f"{ms:.1f} ms per step (server + env)")
        env.close()


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
