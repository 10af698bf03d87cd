"""Training a Decision Transformer on a corridor dataset: ``run(config, dataset, out)``.

AdamW (weight decay on weight matrices only), linear warmup then cosine decay to 10%, gradient
clipping, optional bf16 autocast, CleanRL-style metric names to TensorBoard, a progress bar, and
checkpoints that hold the weights and the full config. Resuming with a config other than the
saved one is an error. Per-epoch evaluation is a callback: training never imports the workers.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from datasets import ContextWindowSampler, TrajectoryDataset
from training.config import ModelConfig, TrainConfig
from training.models import DecisionTransformer

log = logging.getLogger(__name__)

CHECKPOINT = "model.pt"


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def config_to_json(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_json(obj: dict) -> TrainConfig:
    obj = dict(obj)
    obj["model"] = ModelConfig(**obj["model"])
    obj["betas"] = tuple(obj["betas"])
    return TrainConfig(**obj)


def lr_factor(progress: float, warmup: float, total: float) -> float:
    """Linear warmup to 1, then cosine decay to 0.1 (the original DT schedule)."""
    if progress < warmup:
        return progress / max(1.0, warmup)
    frac = (progress - warmup) / max(1.0, total - warmup)
    return max(0.1, 0.5 * (1.0 + math.cos(math.pi * min(frac, 1.0))))


def batch_to_tensors(batch, device: torch.device) -> dict[str, torch.Tensor]:
    return {
        "returns_to_go": torch.from_numpy(batch.returns_to_go).to(device),
        "obs": torch.from_numpy(batch.obs).to(device),
        "actions": torch.from_numpy(batch.actions).to(device),
        "timesteps": torch.from_numpy(batch.timesteps).to(device),
        "mask": torch.from_numpy(batch.mask).to(device),
    }


@torch.no_grad()
def action_accuracy(model: DecisionTransformer, sampler: ContextWindowSampler, batches: int, device: torch.device) -> dict:
    """Per-sub-action accuracy of argmax predictions, beside that of always predicting the majority class."""
    model.eval()
    preds, labels = [], []
    for _ in range(batches):
        t = batch_to_tensors(sampler.sample(), device)
        logits = model(t["returns_to_go"], t["obs"], t["actions"], t["timesteps"], t["mask"])
        real = t["mask"].cpu().numpy().astype(bool)
        preds.append(torch.stack([p.argmax(-1) for p in torch.split(logits, (3, 3, 3, 2), dim=-1)], -1).cpu().numpy()[real])
        labels.append(t["actions"].cpu().numpy()[real])
    model.train()
    pred, lab = np.concatenate(preds), np.concatenate(labels)
    accuracy = [float((pred[:, j] == lab[:, j]).mean()) for j in range(4)]
    majority = [float(np.bincount(lab[:, j], minlength=n).max() / len(lab)) for j, n in enumerate((3, 3, 3, 2))]
    return {"accuracy": accuracy, "majority": majority, "steps": int(len(lab))}


def run(
    config: TrainConfig,
    dataset: TrajectoryDataset,
    out: Path,
    *,
    resume: bool = False,
    evaluate: Callable[[DecisionTransformer, int], dict] | None = None,
    progress: bool = True,
    on_step: Callable[[dict], None] | None = None,
    stop: Callable[[], bool] | None = None,
) -> dict:
    """Train; returns the final metrics. ``evaluate(model, epoch)`` runs after each epoch if given;
    ``on_step(metrics)`` every 10 steps; ``stop()`` true ends training early with a checkpoint
    (the metrics then say ``stopped``; the run can be resumed)."""
    out = Path(out)
    ckpt_path = out / CHECKPOINT
    torch.manual_seed(config.seed)
    device = resolve_device(config.device)
    model = DecisionTransformer(config.model).to(device)
    optimizer = torch.optim.AdamW(model.param_groups(config.weight_decay), lr=config.learning_rate, betas=config.betas)
    state = {"step": 0, "tokens": 0, "epoch": 0}
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume given but {ckpt_path} does not exist")
        saved = torch.load(ckpt_path, map_location=device, weights_only=True)
        saved_config = config_from_json(json.loads(saved["config"]))
        if saved_config != config:
            saved_json, asked_json = config_to_json(saved_config), config_to_json(config)
            diff = {k: (v, asked_json.get(k)) for k, v in saved_json.items() if asked_json.get(k) != v}
            raise ValueError(f"--resume with a different config than {ckpt_path} was trained with: {diff} (saved, requested)")
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        state = dict(saved["state"])
    elif ckpt_path.exists():
        raise FileExistsError(f"{ckpt_path} already exists; pass --resume to continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    summary = dataset.summary()
    (out / "data.json").write_text(json.dumps({"path": summary["path"], "episodes": summary["episodes"], "steps": summary["steps"],
                                               "return": summary["return"], "policy": summary["provenance"]["policy"]}, indent=2))
    steps_used = min(dataset.num_steps, config.max_timesteps)
    steps_per_epoch = max(1, steps_used // config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    labels_per_step = config.batch_size * config.model.context_len
    if config.warmup_unit == "steps":
        warmup, total = config.warmup, total_steps
    else:
        warmup, total = config.warmup, total_steps * labels_per_step
    sampler = ContextWindowSampler(dataset, config.model.context_len, config.batch_size, mode=config.sampler_mode,
                                   seed=config.seed + state["step"], in_memory=config.in_memory)
    writer = _summary_writer(out)
    bar = _progress_bar(total_steps, state["step"], progress)
    metrics: dict = {}
    model.train()
    t_start = time.perf_counter()
    sample_time = 0.0
    while state["step"] < total_steps:
        if stop is not None and stop():
            metrics["stopped"] = True
            break
        t0 = time.perf_counter()
        batch = batch_to_tensors(sampler.sample(), device)
        t1 = time.perf_counter()
        sample_time += t1 - t0
        progress_units = state["step"] if config.warmup_unit == "steps" else state["tokens"]
        lr = config.learning_rate * lr_factor(progress_units, warmup, total)
        for group in optimizer.param_groups:
            group["lr"] = lr
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.bf16):
            logits = model(batch["returns_to_go"], batch["obs"], batch["actions"], batch["timesteps"], batch["mask"])
        loss = model.loss(logits.float(), batch["actions"], batch["mask"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        state["step"] += 1
        state["tokens"] += int(batch["mask"].sum())
        elapsed = time.perf_counter() - t_start
        tokens_per_s = state["step"] * labels_per_step * config.model.tokens_per_step / max(elapsed, 1e-9)
        if state["step"] % 10 == 0 or state["step"] == total_steps:
            writer.add_scalar("losses/action_loss", loss.item(), state["step"])
            writer.add_scalar("losses/grad_norm", float(grad_norm), state["step"])
            writer.add_scalar("charts/learning_rate", lr, state["step"])
            writer.add_scalar("charts/tokens_per_second", tokens_per_s, state["step"])
            writer.add_scalar("charts/sampler_seconds_per_batch", sample_time / state["step"], state["step"])
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}", lr=f"{lr:.2e}")
        metrics = {"step": state["step"], "loss": loss.item(), "lr": lr, "tokens_per_second": tokens_per_s,
                   "sampler_seconds_per_batch": sample_time / state["step"], "total_steps": total_steps,
                   "epoch": state["epoch"]}
        if on_step is not None and (state["step"] % 10 == 0 or state["step"] == total_steps):
            on_step(metrics)
        if state["step"] % steps_per_epoch == 0:
            state["epoch"] += 1
            save_checkpoint(ckpt_path, model, optimizer, config, state)
            if evaluate is not None:
                result = evaluate(model, state["epoch"])
                for key, value in result.items():
                    if isinstance(value, (int, float)):
                        writer.add_scalar(f"charts/eval_{key}", value, state["step"])
                metrics["eval"] = result
                model.train()
    bar.close()
    writer.close()
    save_checkpoint(ckpt_path, model, optimizer, config, state)
    if not metrics.get("stopped"):  # metrics.json marks a finished run
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def save_checkpoint(path: Path, model, optimizer, config: TrainConfig, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "config": json.dumps(config_to_json(config)),
                "state": state}, tmp)
    tmp.replace(path)


def load_model(path: Path, device: str = "cpu") -> tuple[DecisionTransformer, TrainConfig]:
    saved = torch.load(Path(path), map_location=device, weights_only=True)
    config = config_from_json(json.loads(saved["config"]))
    model = DecisionTransformer(config.model)
    model.load_state_dict(saved["model"])
    model.eval()
    return model, config


def _summary_writer(out: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / "tb"))


def _progress_bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True, disable=not enabled)
