"""A session step of two versions of ``training/dt_player.py``, interleaved in one process.

    python benchmarks/bench_step_ab.py --old OLD/training/dt_player.py [--run runs/cpu_msat]
                                       [--old-heads OLD/training/models/heads.py]
                                       [--steps 600] [--sessions 1] [--gap-ms 0] [--sample]

On a shared machine the same step measures 3.3-6.5 ms from one run to the next, so a change of a
few percent cannot be seen by running old and new code one after the other. This loads the old
file as a module of its own beside the current one (its imports resolve to the current tree: only
``dt_player`` differs), gives each version its own players of the same model, and alternates their
steps (old, new, new, old, ...), so both see the same machine (with ``--old-heads``, the old
version's players play a copy of the model whose action heads are the old file's). It prints each
version's median step (``act_together``, bf16 where the CPU runs it natively, one torch thread,
pinned to one core), their ratio, and whether the two chose the same actions at every step. Without ``--run``, a tiny
model is trained first (seconds). A gap between steps (``--gap-ms``) stands for a client's round
trip, after which the caches are cooler.
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def load_module(path: Path, name: str):
    """The Python file at ``path`` as a module ``name`` of its own, beside the one the tree imports."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", type=Path, required=True, help="the other version's training/dt_player.py (e.g. in a git worktree)")
    ap.add_argument("--old-heads", type=Path, help="the other version's training/models/heads.py, for the old players' model")
    ap.add_argument("--run", type=Path, help="training run directory (model.pt); default: train a tiny one")
    ap.add_argument("--steps", type=int, default=600, help="measured steps of each version (bounded to 5000)")
    ap.add_argument("--sessions", type=int, default=1, help="sessions stepped together (one batch)")
    ap.add_argument("--gap-ms", type=float, default=0.0, help="sleep before each step (a client's round trip)")
    ap.add_argument("--sample", action="store_true", help="sampling players (default: greedy, as bench_serving.py)")
    args = ap.parse_args()

    import torch

    import training.dt_player as new
    from hardware import cpu_model, native_cpu_bf16
    from training.train import load_model

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_serving import tiny_run

    old = load_module(args.old.resolve(), "old_dt_player")
    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    bf16, why = native_cpu_bf16()
    tmp = Path(tempfile.mkdtemp(prefix="corridor-bench-"))
    try:
        run_dir = args.run or tiny_run(tmp)
        model, _ = load_model(run_dir / "model.pt")
        B, K = args.sessions, model.cfg.context_len
        frames = np.random.default_rng(0).integers(0, 256, (64, 3, 72, 128), dtype=np.uint8)
        models = {old: model, new: model}
        if args.old_heads:
            models[old] = copy.deepcopy(model)
            models[old].heads = load_module(args.old_heads.resolve(), "old_heads").ActionHeads(model.cfg.head_groups)
        players = {m: [m.DecisionTransformerPolicy(models[m], 1, 20.0, greedy=not args.sample, seed=k) for k in range(B)]
                   for m in (old, new)}
        times: dict = {old: [], new: []}
        actions: dict = {old: [], new: []}
        for i in range(K + 10 + min(args.steps, 5000)):  # fill the contexts first (not measured)
            for m in ((old, new) if i % 2 else (new, old)):
                if args.gap_ms:
                    time.sleep(args.gap_ms / 1000)
                t0 = time.perf_counter()
                chosen = m.act_together(players[m], frames[(np.arange(B) + i) % 64], bf16=bf16)
                dt = time.perf_counter() - t0
                for p in players[m]:
                    p.observe(0, 0.01)
                actions[m].append(chosen)
                if i >= K + 10:
                    times[m].append(dt)
        same = all(np.array_equal(a, b) for a, b in zip(actions[old], actions[new]))
        o, n = (float(np.median(times[m])) * 1e3 for m in (old, new))
        print(f"# {cpu_model()} ({why}), 1 torch thread, {B} session(s), gap {args.gap_ms:g} ms, "
              f"{'sampling' if args.sample else 'greedy'}; old {args.old}" + (f" and {args.old_heads}" if args.old_heads else ""))
        print(f"old {o:.3f} ms   new {n:.3f} ms   new/old {n / o:.3f}   same actions at every step: {same}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
