"""Concurrent session steps through the micro-batcher, without the server: what batching alone costs.

    python benchmarks/bench_batching.py [--run runs/cpu_msat] [--clients 8] [--seconds 5]
                                        [--round-trip-ms 1] [--old OLD/services/batching.py] [--rounds 2]

Each of ``--clients`` threads owns a one-environment player and steps it as the server does
(``services.batching.MicroBatcher`` with one slot per core, ``training.dt_player.act_together``),
sleeping ``--round-trip-ms`` between its steps for a client's round trip. It prints steps/s, the
mean batch and the process's CPU ms per step. With ``--old``, that version of the batcher module
is loaded beside the current one and the two take turns (``--rounds`` each, same players, same
machine), so a change to the batcher is measured against the code before it in one run. Without
``--run``, a tiny model is trained first (seconds).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def measure(batching, players, frames, bf16: bool, seconds: float, round_trip_s: float) -> tuple[float, float, float]:
    """-> (steps/s, mean batch, CPU ms per step) of the players stepping through one new batcher."""
    from services.limits import inference_slots
    from training.dt_player import act_together

    def run_batch(items):
        return list(act_together([p for p, _ in items], np.stack([f for _, f in items]), bf16=bf16))

    slots = inference_slots(1)
    batcher = batching.MicroBatcher(run_batch, max_wait_s=0.002, slots=batching.CoreSlots(slots) if slots else None)
    counts = [0] * len(players)
    stop = time.perf_counter() + seconds

    def client(k: int) -> None:
        i = 0
        while time.perf_counter() < stop:
            batcher.submit((players[k], frames[(i + 7 * k) % len(frames)]), client=k)
            players[k].observe(0, 0.01)
            counts[k] += 1
            i += 1
            time.sleep(round_trip_s)

    cpu0, t0 = time.process_time(), time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(len(players))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    steps = sum(counts)
    return steps / (time.perf_counter() - t0), batcher.items / max(1, batcher.batches), 1e3 * (time.process_time() - cpu0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="training run directory (model.pt); default: train a tiny one")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=5.0, help="per measurement (bounded to 30)")
    ap.add_argument("--round-trip-ms", type=float, default=1.0, help="each client's sleep between its steps")
    ap.add_argument("--old", type=Path, help="another version's services/batching.py, to take turns with")
    ap.add_argument("--rounds", type=int, default=2, help="measurements of each version (bounded to 5)")
    args = ap.parse_args()

    import torch

    import services.batching as current
    from hardware import cpu_model, native_cpu_bf16
    from services.limits import machine_cores
    from training.dt_player import DecisionTransformerPolicy, act_together
    from training.train import load_model

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_serving import tiny_run
    from bench_step_ab import load_module

    torch.set_num_threads(1)
    bf16, why = native_cpu_bf16()
    versions = [("current", current)] + ([("old", load_module(args.old.resolve(), "old_batching"))] if args.old else [])
    tmp = Path(tempfile.mkdtemp(prefix="corridor-bench-"))
    try:
        run_dir = args.run or tiny_run(tmp)
        model, _ = load_model(run_dir / "model.pt")
        frames = np.random.default_rng(0).integers(0, 256, (64, 3, 72, 128), dtype=np.uint8)
        players = [DecisionTransformerPolicy(model, 1, 20.0, greedy=True, seed=k) for k in range(args.clients)]
        for i in range(model.cfg.context_len + 5):  # full contexts, the traced graphs made
            act_together(players, frames[(np.arange(args.clients) + i) % 64], bf16=bf16)
        print(f"# {cpu_model()}, {machine_cores()} cores ({why}); {args.clients} clients, {args.round_trip_ms:g} ms round trip, "
              f"1 torch thread, one batch slot per core")
        for r in range(min(args.rounds, 5)):
            for name, batching in (versions if r % 2 == 0 else versions[::-1]):
                sps, batch, cpu = measure(batching, players, frames, bf16, min(args.seconds, 30.0), args.round_trip_ms / 1000)
                print(f"{name}: {sps:.0f} steps/s, mean batch {batch:.2f}, CPU {cpu:.3f} ms a step")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
