"""Decision Transformer training benchmark: tokens/s, seconds per step, achieved FLOP/s against
the matmul peak measured in the same run, peak memory, and sampler time beside step time.

    python benchmarks/bench_training.py --data DATASET_DIR [--presets cpu,thesis] [--steps 3]

Each (preset, variant) runs in its own process so peak memory is its own.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import time


def matmul_peak(dtype_name: str, n: int = 2048, reps: int = 10) -> float:
    import torch

    dtype = getattr(torch, dtype_name)
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t)


def _measure(data: str, preset: str, variant: str, steps: int, queue) -> None:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from datasets import ContextWindowSampler, TrajectoryDataset
    from training.config import preset_config
    from training.models import DecisionTransformer
    from training.train import batch_to_tensors

    cfg = preset_config(preset, variant=variant)
    torch.manual_seed(0)
    model = DecisionTransformer(cfg.model)
    opt = torch.optim.AdamW(model.param_groups(cfg.weight_decay), lr=1e-4)
    with TrajectoryDataset.open(data) as ds:
        sampler = ContextWindowSampler(ds, cfg.model.context_len, cfg.batch_size, seed=0, in_memory=True)

        def step(batch, count_flops=False):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                logits = model(batch["returns_to_go"], batch["obs"], batch["actions"], batch["timesteps"], batch["mask"])
            loss = model.loss(logits.float(), batch["actions"], batch["mask"])
            opt.zero_grad()
            loss.backward()
            opt.step()

        batch = batch_to_tensors(sampler.sample(), torch.device("cpu"))
        counter = FlopCounterMode(display=False)
        with counter:
            step(batch)
        flops = counter.get_total_flops()
        sample_s, step_s = 0.0, 0.0
        for _ in range(steps):
            t0 = time.perf_counter()
            batch = batch_to_tensors(sampler.sample(), torch.device("cpu"))
            t1 = time.perf_counter()
            step(batch)
            t2 = time.perf_counter()
            sample_s += t1 - t0
            step_s += t2 - t1
    tokens = cfg.batch_size * cfg.model.context_len * cfg.model.tokens_per_step
    queue.put(dict(preset=preset, variant=variant, bf16=cfg.bf16, tokens=tokens, step_s=step_s / steps, sample_s=sample_s / steps,
                   flops=flops, peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True)
    parser.add_argument("--presets", default="cpu,thesis")
    parser.add_argument("--variants", default="baseline,mat,msat")
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args()
    fp32, bf16 = matmul_peak("float32"), matmul_peak("bfloat16")
    print(f"# matmul peak on this machine now: fp32 {fp32 / 1e9:.0f} GFLOP/s, bf16 {bf16 / 1e9:.0f} GFLOP/s")
    print(f"{'preset':7s} {'variant':9s} {'tokens/step':>11s} {'s/step':>7s} {'tokens/s':>9s} {'GFLOP/step':>10s} "
          f"{'GFLOP/s':>8s} {'of peak':>7s} {'sampler s':>9s} {'peak RSS MB':>11s}")
    ctx = mp.get_context("spawn")
    for preset in args.presets.split(","):
        for variant in args.variants.split(","):
            q = ctx.Queue()
            p = ctx.Process(target=_measure, args=(args.data, preset, variant, args.steps, q))
            p.start()
            r = q.get()
            p.join()
            achieved = r["flops"] / r["step_s"]
            peak = bf16 if r["bf16"] else fp32
            print(f"{preset:7s} {variant:9s} {r['tokens']:11d} {r['step_s']:7.2f} {r['tokens'] / r['step_s']:9.0f} "
                  f"{r['flops'] / 1e9:10.1f} {achieved / 1e9:8.1f} {achieved / peak:7.1%} {r['sample_s']:9.3f} {r['peak_rss_mb']:11.0f}")


if __name__ == "__main__":
    main()
