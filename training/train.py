"""Training a Decision Transformer on a corridor dataset: ``train(config, dataset, out)``.

AdamW (weight decay on weight matrices only), linear warmup then cosine decay to 10%, gradient
clipping, bf16 autocast where the machine runs it natively (``training.precision``),
CleanRL-style metric names to TensorBoard, a progress bar, and a per-step loss curve
(``losses.csv``).

A run survives interruption. ``model.pt`` is written atomically (temporary file, then rename)
every ``checkpoint_every`` seconds, at each epoch's end, and when ``stop()`` turns true or, with
``handle_signals``, on SIGTERM/SIGINT. It holds the weights, the optimizer, the step counters,
the sampler's and torch's RNG states and the loss curve, so ``resume=True`` continues mid-epoch
with the very batches and dropout masks the uninterrupted run would have drawn. Resuming with a
config other than the saved one is an error. Per-epoch evaluation is a callback: training never
imports the workers.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import math
import pickle
import signal
import struct
import threading
import time
import weakref
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from datasets import ContextWindowSampler, TrajectoryDataset
from datasets.manifest import MANIFEST_NAME
from datasets.schema import ACTION_NVEC
from training.action_structure import resolve_groups
from training.config import AUTO_GROUPS, ModelConfig, TrainConfig
from training.models import DecisionTransformer
from training.precision import Precision, machine_info, resolve_precision
from training.progress import cpu_seconds_per_step

log = logging.getLogger(__name__)

CHECKPOINT = "model.pt"
LOSS_CURVE = "losses.csv"
CURVE_COLUMNS = ("step", "loss", "lr", "grad_norm")
DEFAULT_CHECKPOINT_EVERY_S = 300.0


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        why = "it is a CPU-only build" if not torch.backends.cuda.is_built() else "it sees no CUDA device"
        raise ValueError(f"device {device!r}, but this torch cannot run CUDA ({why}); use device 'cpu' or 'auto'")
    return torch.device(device)


def config_to_json(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_json(obj: dict) -> TrainConfig:
    obj = dict(obj)
    obj["model"] = ModelConfig(**obj["model"])
    obj["betas"] = tuple(obj["betas"])
    if isinstance(obj.get("bf16"), bool):  # checkpoints from before bf16 had an 'auto' mode
        obj["bf16"] = "on" if obj["bf16"] else "off"
    return TrainConfig(**obj)


def lr_factor(progress: float, warmup: float, total: float) -> float:
    """Linear warmup to 1, then cosine decay to 0.1 (the original DT schedule)."""
    if progress < warmup:
        return progress / max(1.0, warmup)
    frac = (progress - warmup) / max(1.0, total - warmup)
    return max(0.1, 0.5 * (1.0 + math.cos(math.pi * min(frac, 1.0))))


def batch_to_tensors(batch, device: torch.device) -> dict[str, torch.Tensor]:
    """numpy batch -> tensors without copies on CPU (channels-last frames keep their strides)."""
    return {
        "returns_to_go": torch.from_numpy(batch.returns_to_go).to(device),
        "obs": torch.from_numpy(batch.obs).to(device),
        "actions": torch.from_numpy(batch.actions).to(device),
        "timesteps": torch.from_numpy(batch.timesteps).to(device),
        "mask": torch.from_numpy(batch.mask).to(device),
    }


def train_step(model: DecisionTransformer, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor],
               precision: Precision, grad_clip: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One optimizer step; returns (loss, gradient norm) as tensors. The benchmark times this very function."""
    device_type = batch["obs"].device.type
    with torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision.bf16):
        logits = model(batch["returns_to_go"], batch["obs"], batch["actions"], batch["timesteps"], batch["mask"])
    loss = model.loss(logits.float(), batch["actions"], batch["mask"])
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return loss.detach(), grad_norm


def make_optimizer(model: DecisionTransformer, config: TrainConfig) -> torch.optim.Optimizer:
    return torch.optim.AdamW(model.param_groups(config.weight_decay), lr=config.learning_rate, betas=config.betas)


@torch.no_grad()
def action_accuracy(model: DecisionTransformer, sampler: ContextWindowSampler, batches: int, device: torch.device) -> dict:
    """Per-sub-action accuracy of argmax predictions, beside that of always predicting the majority class."""
    model.eval()
    preds, labels = [], []
    for _ in range(batches):
        t = batch_to_tensors(sampler.sample(), device)
        logits = model(t["returns_to_go"], t["obs"], t["actions"], t["timesteps"], t["mask"])
        real = t["mask"].cpu().numpy().astype(bool)
        preds.append(model.heads.argmax(logits).cpu().numpy()[real])
        labels.append(t["actions"].cpu().numpy()[real])
    model.train()
    pred, lab = np.concatenate(preds), np.concatenate(labels)
    accuracy = [float((pred[:, j] == lab[:, j]).mean()) for j in range(len(ACTION_NVEC))]
    majority = [float(np.bincount(lab[:, j], minlength=n).max() / len(lab)) for j, n in enumerate(ACTION_NVEC)]
    return {"accuracy": accuracy, "majority": majority, "steps": int(len(lab))}


@dataclasses.dataclass
class _Schedule:
    """How many steps the run takes, and how the learning rate moves along them."""

    steps_per_epoch: int
    total_steps: int
    labels_per_step: int
    warmup: float
    total_units: float

    @classmethod
    def of(cls, config: TrainConfig, dataset_steps: int) -> "_Schedule":
        steps_per_epoch = max(1, min(dataset_steps, config.max_timesteps) // config.batch_size)
        total_steps = steps_per_epoch * config.epochs
        labels = config.batch_size * config.model.context_len
        total_units = total_steps if config.warmup_unit == "steps" else total_steps * labels
        return cls(steps_per_epoch, total_steps, labels, config.warmup, total_units)

    def lr(self, config: TrainConfig, state: dict) -> float:
        units = state["step"] if config.warmup_unit == "steps" else state["tokens"]
        return config.learning_rate * lr_factor(units, self.warmup, self.total_units)


@contextlib.contextmanager
def _stop_on_signals(enabled: bool):
    """While active, SIGTERM and SIGINT set a flag (the loop then checkpoints and returns) instead of killing."""
    received: list[int] = []
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield received
        return
    previous = {sig: signal.signal(sig, lambda signum, _frame: received.append(signum)) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield received
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def train(
    config: TrainConfig,
    dataset: TrajectoryDataset,
    out: Path,
    *,
    resume: bool = False,
    evaluate: Callable[[DecisionTransformer, int], dict] | None = None,
    progress: bool = True,
    on_step: Callable[[dict], None] | None = None,
    stop: Callable[[], bool] | None = None,
    checkpoint_every: float = DEFAULT_CHECKPOINT_EVERY_S,
    handle_signals: bool = False,
) -> dict:
    """Train; returns the final metrics. ``evaluate(model, epoch)`` runs after each epoch if given;
    ``on_step(metrics)`` every 10 steps; ``stop()`` true, or a signal with ``handle_signals``, ends
    training early with a checkpoint (the metrics then say ``stopped``; ``resume=True`` continues it).
    ``checkpoint_every`` is in seconds of wall time (0: only at epoch ends and on stopping). A config
    with ``groups = "auto"`` gets the dataset's grouping (``training.action_structure``): the
    checkpoint and ``metrics.json`` record the groups it trained with."""
    out = Path(out)
    ckpt_path = check_run_directory(out, resume)
    device = resolve_device(config.device)
    config = resolve_groups(config, dataset)
    saved = _saved_checkpoint(ckpt_path, config, device) if resume else None  # before the sampler reads the data
    data_facts = {"manifest_sha256": dataset.manifest.sha256(), "steps": dataset.num_steps}
    trained_on = json.loads(saved["dataset"]) if saved is not None and "dataset" in saved else None  # older checkpoints: unknown
    if trained_on is not None and trained_on != data_facts:
        raise ValueError(f"--resume on another dataset than {ckpt_path} was trained on: {trained_on} (saved), "
                         f"{data_facts} ({dataset.directory})")
    precision = resolve_precision(config.bf16, device)
    machine = machine_info(device, precision)
    log.info("precision %s: %s (%s, %d threads)", precision.name, precision.reason, machine["cpu"], machine["threads"])
    torch.manual_seed(config.seed)
    model = DecisionTransformer(config.model).to(device)
    model.windows = config.sampler_mode  # its players show contexts as these windows
    optimizer = make_optimizer(model, config)
    sampler = ContextWindowSampler(dataset, config.model.context_len, config.batch_size, mode=config.sampler_mode,
                                   seed=config.seed, in_memory=config.in_memory)
    # wall_s counts every second the run took, paused (SIGSTOP) or not; cpu_s only those its
    # process computed, so cpu_s / threads per step is what a step costs on this machine
    state = {"step": 0, "tokens": 0, "epoch": 0, "wall_s": 0.0, "cpu_s": 0.0}
    curve: list[tuple[int, float, float, float]] = []
    if saved is not None:
        state, curve = _restore(saved, config, model, optimizer, sampler)
        log.info("resumed %s at step %d", ckpt_path, state["step"])
    out.mkdir(parents=True, exist_ok=True)
    summary = dataset.summary()
    (out / "data.json").write_text(json.dumps({"dataset": dataset.directory.name, "episodes": summary["episodes"], "steps": summary["steps"],
                                               "return": summary["return"], "policy": summary["provenance"]["policy"],
                                               "manifest_sha256": dataset.manifest.sha256()}, indent=2))
    schedule = _Schedule.of(config, dataset.num_steps)
    total_steps = schedule.total_steps
    writer = _summary_writer(out)
    writer.add_text("charts/precision", f"{precision.name}: {precision.reason}", state["step"])
    bar = _progress_bar(total_steps, state["step"], progress)
    metrics: dict = {}
    model.train()
    t_session, cpu_session = time.perf_counter(), time.process_time()
    wall_before, cpu_before = state["wall_s"], state["cpu_s"]
    last_checkpoint = time.monotonic()
    sample_time = 0.0
    steps_this_session = 0

    def checkpoint() -> None:
        state["wall_s"] = wall_before + time.perf_counter() - t_session
        if cpu_before is not None:
            state["cpu_s"] = cpu_before + time.process_time() - cpu_session
        save_checkpoint(ckpt_path, model, optimizer, config, state, sampler=sampler, curve=curve, dataset=data_facts)
        _write_curve(out / LOSS_CURVE, curve)

    with _stop_on_signals(handle_signals) as signals:
        while state["step"] < total_steps:
            if signals or (stop is not None and stop()):
                metrics["stopped"] = True
                if signals:
                    metrics["signal"] = signal.Signals(signals[0]).name
                break
            t0 = time.perf_counter()
            batch = batch_to_tensors(sampler.sample(), device)
            sample_time += time.perf_counter() - t0
            lr = schedule.lr(config, state)
            for group in optimizer.param_groups:
                group["lr"] = lr
            loss_t, grad_norm_t = train_step(model, optimizer, batch, precision, config.grad_clip)
            loss, grad_norm = float(loss_t), float(grad_norm_t)
            state["step"] += 1
            state["tokens"] += int(batch["mask"].sum())
            steps_this_session += 1
            curve.append((state["step"], loss, lr, grad_norm))
            elapsed = time.perf_counter() - t_session
            tokens_per_s = steps_this_session * schedule.labels_per_step * config.model.tokens_per_step / max(elapsed, 1e-9)
            metrics = {"step": state["step"], "loss": loss, "lr": lr, "tokens_per_second": tokens_per_s,
                       "steps_per_second": steps_this_session / max(elapsed, 1e-9),
                       "cpu_seconds_per_step": cpu_seconds_per_step(time.process_time() - cpu_session, machine["threads"], steps_this_session),
                       "sampler_seconds_per_batch": sample_time / steps_this_session, "total_steps": total_steps,
                       "epoch": state["epoch"]}
            if state["step"] % 10 == 0 or state["step"] == total_steps:
                writer.add_scalar("losses/action_loss", loss, state["step"])
                writer.add_scalar("losses/grad_norm", grad_norm, state["step"])
                writer.add_scalar("charts/learning_rate", lr, state["step"])
                writer.add_scalar("charts/tokens_per_second", tokens_per_s, state["step"])
                writer.add_scalar("charts/SPS", metrics["steps_per_second"], state["step"])
                writer.add_scalar("charts/sampler_seconds_per_batch", metrics["sampler_seconds_per_batch"], state["step"])
                if on_step is not None:
                    on_step(metrics)
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3f}", lr=f"{lr:.2e}")
            if state["step"] % schedule.steps_per_epoch == 0:
                state["epoch"] += 1
                checkpoint()
                last_checkpoint = time.monotonic()
                if evaluate is not None:
                    result = evaluate(model, state["epoch"])
                    for key, value in result.items():
                        if isinstance(value, (int, float)):
                            writer.add_scalar(f"charts/eval_{key}", value, state["step"])
                    metrics["eval"] = result
                    model.train()
            elif checkpoint_every and time.monotonic() - last_checkpoint >= checkpoint_every:
                checkpoint()
                last_checkpoint = time.monotonic()
        bar.close()
        writer.close()
        checkpoint()
    if "loss" not in metrics and curve:  # nothing left to train this session
        metrics["loss"] = curve[-1][1]
    metrics.update(step=state["step"], total_steps=total_steps, wall_s=state["wall_s"], cpu_s=state["cpu_s"], machine=machine,
                   precision=precision.name, precision_reason=precision.reason)
    if config.model.groups:
        metrics["groups"] = [list(group) for group in config.model.groups]
    if not metrics.get("stopped"):  # metrics.json marks a finished run
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def check_run_directory(out: Path, resume: bool, config: TrainConfig | None = None) -> Path:
    """The checkpoint path of a run in ``out``, once it is known that the run can start there: ``out``
    is a directory of its own (not a file, not a dataset, whose shards a run would sit among); with
    ``resume`` the checkpoint must be there (and, given ``config``, be a checkpoint, trained with it
    unless its groups are read from the data), without it must not. Cheap, so the CLI asks it before
    it reads (and checksums) any data."""
    out = Path(out)
    ckpt_path = out / CHECKPOINT
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out}: a file, not a directory; give a directory for the run")
    if (out / MANIFEST_NAME).exists():
        raise FileExistsError(f"--out {out}: a dataset (it holds {MANIFEST_NAME}), not a run directory; give a directory of its own")
    if resume and not ckpt_path.is_file():
        raise FileNotFoundError(f"--resume given but {ckpt_path} does not exist")
    if not resume and ckpt_path.exists():
        raise FileExistsError(f"{ckpt_path} already exists; pass --resume to continue it or choose another --out")
    if resume and config is not None:
        if config.model.groups == AUTO_GROUPS:  # the config is known only with the data; whether it is a checkpoint, now
            _read_checkpoint(ckpt_path, torch.device("cpu"))
        else:
            _saved_checkpoint(ckpt_path, config, torch.device("cpu"))
    return ckpt_path


def _saved_checkpoint(ckpt_path: Path, config: TrainConfig, device) -> dict:
    """The checkpoint to resume, refused (naming what differs) if it was trained with another config."""
    saved, saved_config = _read_checkpoint(ckpt_path, device)
    if saved_config != config:
        saved_json, asked_json = config_to_json(saved_config), config_to_json(config)
        diff = {k: (v, asked_json.get(k)) for k, v in saved_json.items() if asked_json.get(k) != v}
        raise ValueError(f"--resume with a different config than {ckpt_path} was trained with: {diff} (saved, requested)")
    return saved


def _restore(saved: dict, config: TrainConfig, model, optimizer, sampler: ContextWindowSampler) -> tuple[dict, list]:
    model.load_state_dict(saved["model"])
    optimizer.load_state_dict(saved["optimizer"])
    state = {"wall_s": 0.0, "cpu_s": None, **saved["state"]}  # cpu_s: None for a checkpoint older than it (unknown)
    if "sampler_rng" in saved:
        sampler.rng.bit_generator.state = json.loads(saved["sampler_rng"])
        torch.set_rng_state(saved["torch_rng"].cpu())  # loaded onto the training's device; a random state lives on the CPU
        if "cuda_rng" in saved and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([rng.cpu() for rng in saved["cuda_rng"]])
    else:  # a checkpoint from before mid-epoch resume: a fresh stream, as those runs did
        sampler.rng = np.random.default_rng(config.seed + state["step"])
    curve = [tuple(row) for row in saved["curve"].tolist()] if "curve" in saved else []
    curve = [(int(s), loss, lr, g) for s, loss, lr, g in curve if s <= state["step"]]
    return state, curve


def save_checkpoint(path: Path, model, optimizer, config: TrainConfig, state: dict, *,
                    sampler: ContextWindowSampler | None = None, curve: list | None = None, dataset: dict | None = None) -> None:
    """Atomically: a temporary file in the same directory, then rename over the old checkpoint. With the
    random states (the sampler's, torch's and, once CUDA has run, CUDA's: dropout on a GPU draws there)
    and the facts of the ``dataset`` it trains on, a resume continues the very run."""
    payload = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "config": json.dumps(config_to_json(config)),
               "state": dict(state)}
    if sampler is not None:
        payload["sampler_rng"] = json.dumps(sampler.rng.bit_generator.state)
        payload["torch_rng"] = torch.get_rng_state()
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            payload["cuda_rng"] = torch.cuda.get_rng_state_all()
    if dataset is not None:
        payload["dataset"] = json.dumps(dataset)
    if curve is not None:
        payload["curve"] = torch.tensor(curve, dtype=torch.float64).reshape(-1, len(CURVE_COLUMNS))
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def _write_curve(path: Path, curve: list) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CURVE_COLUMNS)
        w.writerows((s, f"{loss:.6g}", f"{lr:.6g}", f"{g:.6g}") for s, loss, lr, g in curve)
    tmp.replace(path)


def read_curve(path: Path) -> list[dict]:
    """The per-step loss curve a run wrote (``losses.csv``)."""
    with open(path, newline="") as fh:
        return [{k: (int(v) if k == "step" else float(v)) for k, v in row.items()} for row in csv.DictReader(fh)]


# what torch.load and reading a checkpoint's entries raise for a file that is not one
_CHECKPOINT_READ_ERRORS = (pickle.UnpicklingError, EOFError, KeyError, RuntimeError, IndexError, TypeError, ValueError, struct.error)


def load_model(path: Path, device: str = "cpu") -> tuple[DecisionTransformer, TrainConfig]:
    """A training run's checkpoint -> (model in eval mode, its config). ValueError naming the file for one
    that is not such a checkpoint (another file, a damaged or empty one, another torch file)."""
    saved, config = _read_checkpoint(path, device)
    try:
        model = DecisionTransformer(config.model)
        model.load_state_dict(saved["model"])
    except _CHECKPOINT_READ_ERRORS as exc:
        raise _not_a_checkpoint(path, exc) from None
    model.windows = config.sampler_mode  # its players show contexts as its training windows
    model.eval()
    return model, config


def _read_checkpoint(path: Path, device) -> tuple[dict, TrainConfig]:
    """(the checkpoint's entries, its config); ValueError naming the file, as ``load_model`` says it."""
    try:
        saved = torch.load(Path(path), map_location=device, weights_only=True)
    except _CHECKPOINT_READ_ERRORS as exc:
        raise _not_a_checkpoint(path, exc, loaded=False) from None
    try:
        return saved, config_from_json(json.loads(saved["config"]))
    except _CHECKPOINT_READ_ERRORS as exc:
        raise _not_a_checkpoint(path, exc) from None


def _not_a_checkpoint(path: Path, exc: BaseException, loaded: bool = True) -> ValueError:
    """The one error for a file that is not a checkpoint; ``loaded=False``: torch.load itself failed."""
    return ValueError(f"{path}: not a checkpoint written by `corridor train` ({_why_not_a_checkpoint(exc, loaded)})")


def _why_not_a_checkpoint(exc: BaseException, loaded: bool) -> str:
    if isinstance(exc, EOFError):
        return "empty, or cut short"
    # torch's own message is about weights_only, not the file; and another file fails anywhere inside
    # torch's unpickler (a text file: a KeyError of a memo index such as 174812789, a struct.error)
    if isinstance(exc, pickle.UnpicklingError) or not loaded and not isinstance(exc, RuntimeError):
        return "not a torch file of tensors"
    if isinstance(exc, KeyError):
        return f"it has no {exc} entry"
    return str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__


_LOADED: dict[tuple, tuple[DecisionTransformer, TrainConfig]] = {}  # the last _LOADED_MAX used, oldest first
_LOADED_MAX = 8
_IN_USE: "weakref.WeakValueDictionary[tuple, DecisionTransformer]" = weakref.WeakValueDictionary()  # every loaded model alive
_CONFIG_OF: "weakref.WeakKeyDictionary[DecisionTransformer, TrainConfig]" = weakref.WeakKeyDictionary()
_LOADED_LOCK = threading.Lock()  # guards the four
_LOADING: dict[tuple, threading.Lock] = {}  # a key being loaded -> the lock its loader holds


def load_model_cached(path: Path) -> tuple[DecisionTransformer, TrainConfig]:
    """``load_model`` once per checkpoint file version in this process (sessions and evaluation
    workers build many players from one model). The model is in eval mode and must not be trained.

    Sessions batch their steps per model object (``services.sessions``), so a checkpoint gives the
    one object for as long as anything holds it: callers at once (the server creates sessions on
    several threads) wait for the one load in flight (8 sessions opened at once had loaded 8 copies
    and never shared a forward pass: batches of 1.0 on average under 8 stream clients, 294 steps/s,
    against 2.9-3.0 and 404-450 steps/s with one load), and a model that dropped out of the last
    ``_LOADED_MAX`` used while sessions still hold it is found again, not loaded a second time."""
    path = Path(path).resolve()
    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size)
    with _LOADED_LOCK:
        if (hit := _cached(key)) is not None:
            return hit
        loading = _LOADING.setdefault(key, threading.Lock())
    with loading:  # one load per key; the others wait for it here
        with _LOADED_LOCK:
            if (hit := _cached(key)) is not None:
                return hit
        try:
            model, config = load_model(path)
            with _LOADED_LOCK:
                _IN_USE[key], _CONFIG_OF[model] = model, config
                return _cached(key)
        finally:
            with _LOADED_LOCK:
                _LOADING.pop(key, None)


def _cached(key: tuple) -> tuple[DecisionTransformer, TrainConfig] | None:
    """The cached (model, config) of ``key``, now the most recently used; None if no such model is alive (lock held)."""
    hit = _LOADED.pop(key, None)
    if hit is None and (model := _IN_USE.get(key)) is not None:
        hit = (model, _CONFIG_OF[model])
    if hit is not None:
        _LOADED[key] = hit
        while len(_LOADED) > _LOADED_MAX:
            _LOADED.pop(next(iter(_LOADED)))
    return hit


def _summary_writer(out: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / "tb"))


def _progress_bar(total: int, initial: int, enabled: bool):
    from training.progress import progress_bar

    return progress_bar(total, initial=initial, enabled=enabled)
