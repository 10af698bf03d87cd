"""``corridor train``: a Decision Transformer (any registered variant) on a dataset, with an
override flag for every hyperparameter of the preset and an evaluation after each epoch."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Annotated, Optional

import typer

from services.cli.options import Bf16Mode, CheckpointEvery, Device, PeMode, Preset, SamplerMode, Variant, WarmupUnit, fail

app = typer.Typer()


@app.command("train")
def train_dt(
    data: Annotated[Path, typer.Option(help="training dataset directory")],
    out: Annotated[Path, typer.Option(help="run directory (checkpoint, TensorBoard, metrics)")],
    variant: Annotated[Variant, typer.Option(help="action tokeniser")] = "baseline",
    pe: Annotated[PeMode, typer.Option(help="position encoding")] = "standard",
    groups: Annotated[Optional[str], typer.Option(
        help="variant grouped: the sub-actions of each token, e.g. turn+attack,move+strafe, or auto (from the data's "
             "action structure, `corridor dataset actions`; the default)")] = None,
    preset: Preset = "cpu",
    seed: Annotated[int, typer.Option(help="training seed")] = 0,
    resume: Annotated[bool, typer.Option(help="continue the run in --out (same config only)")] = False,
    n_layer: Annotated[Optional[int], typer.Option(help="override: transformer blocks")] = None,
    n_head: Annotated[Optional[int], typer.Option(help="override: attention heads")] = None,
    d_model: Annotated[Optional[int], typer.Option(help="override: token width")] = None,
    context_len: Annotated[Optional[int], typer.Option(help="override: K steps per window")] = None,
    max_timestep: Annotated[Optional[int], typer.Option(help="override: size of the global timestep embedding")] = None,
    embd_pdrop: Annotated[Optional[float], typer.Option(help="override: embedding dropout")] = None,
    resid_pdrop: Annotated[Optional[float], typer.Option(help="override: residual dropout")] = None,
    attn_pdrop: Annotated[Optional[float], typer.Option(help="override: attention dropout")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="override: batch size")] = None,
    learning_rate: Annotated[Optional[float], typer.Option(help="override: peak learning rate")] = None,
    betas: Annotated[Optional[str], typer.Option(help="override: AdamW betas, B1,B2")] = None,
    weight_decay: Annotated[Optional[float], typer.Option(help="override: AdamW weight decay")] = None,
    grad_clip: Annotated[Optional[float], typer.Option(help="override: gradient-norm clip")] = None,
    warmup: Annotated[Optional[int], typer.Option(help="override: warmup length")] = None,
    warmup_unit: Annotated[Optional[WarmupUnit], typer.Option(help="override: what warmup counts (optimizer steps or action tokens)")] = None,
    epochs: Annotated[Optional[int], typer.Option(help="override: epochs")] = None,
    max_timesteps: Annotated[Optional[int], typer.Option(help="override: dataset steps an epoch covers at most")] = None,
    sampler_mode: Annotated[Optional[SamplerMode], typer.Option(help="override: context windows")] = None,
    in_memory: Annotated[Optional[bool], typer.Option("--in-memory/--from-shards", help="override: load the frames into memory first, "
                                                      "or read each window from the shards")] = None,
    device: Annotated[Optional[Device], typer.Option(help="override: device")] = None,
    bf16: Annotated[Optional[Bf16Mode], typer.Option(help="override: bf16 autocast (auto: where the hardware runs it natively)")] = None,
    checkpoint_every: CheckpointEvery = 300.0,
    eval_episodes: Annotated[int, typer.Option(min=0, help="episodes played after each epoch (0: none)")] = 10,
    eval_envs: Annotated[int, typer.Option(min=1, help="environments stepped together in the per-epoch evaluation")] = 4,
    verify_checksums: Annotated[bool, typer.Option(help="check every shard's SHA-256 against the manifest before training")] = True,
) -> None:
    """Train a Decision Transformer on a dataset (--variant: how it tokenises actions)."""
    # lazy
    from datasets import DatasetError, TrajectoryDataset
    from training.config import format_groups, preset_config
    from training.dt_player import resolve_target_rtg
    from training.train import check_run_directory, resolve_device, train

    overrides = dict(groups=groups, n_layer=n_layer, n_head=n_head, d_model=d_model, context_len=context_len, max_timestep=max_timestep,
                     embd_pdrop=embd_pdrop, resid_pdrop=resid_pdrop, attn_pdrop=attn_pdrop, batch_size=batch_size,
                     learning_rate=learning_rate, weight_decay=weight_decay, grad_clip=grad_clip, warmup=warmup,
                     warmup_unit=warmup_unit, epochs=epochs, max_timesteps=max_timesteps, sampler_mode=sampler_mode,
                     in_memory=in_memory, device=device, bf16=bf16)
    try:
        if betas is not None:
            overrides["betas"] = _betas(betas)
        config = preset_config(preset, variant=variant, pe=pe, seed=seed, **overrides)
        check_run_directory(out, resume, config)  # the output, a resumed config and the device first: checking the data takes long
        resolve_device(config.device)
        with TrajectoryDataset.open(data, verify_checksums=verify_checksums) as dataset:
            auto_target, _ = resolve_target_rtg("auto", float(dataset.episode_returns.max()))
            evaluate_epoch = _epoch_evaluator(eval_episodes, eval_envs, auto_target, seed) if eval_episodes else None
            metrics = train(config, dataset, out, resume=resume, evaluate=evaluate_epoch,
                          checkpoint_every=checkpoint_every, handle_signals=True)
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        fail(str(exc), 2)
    except DatasetError as exc:
        fail(str(exc))
    if metrics.get("stopped"):
        signum = getattr(signal, metrics.get("signal", "SIGINT"), signal.SIGINT)
        fail(f"stopped by {metrics.get('signal', 'request')} at step {metrics['step']} of {metrics['total_steps']}: "
             f"checkpoint {out / 'model.pt'}; continue with the same command and --resume", 128 + int(signum))
    grouping = f" (groups {format_groups(metrics['groups'])})" if metrics.get("groups") else ""
    typer.echo(f"trained {variant}/{pe}{grouping}: {metrics['step']} steps, loss {metrics['loss']:.3f}, "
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


def _betas(text: str) -> tuple[float, float]:
    try:
        b1, b2 = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--betas must be two numbers, B1,B2 (e.g. 0.9,0.95), got {text!r}") from None
    return b1, b2
