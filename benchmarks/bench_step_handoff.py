"""What the event loop pays to hand a session step to a thread and get its answer back.

    python benchmarks/bench_step_handoff.py [--n 3000] [--rounds 3]

A session step blocks its thread while its batch runs, so the server's async routes hand each step
to a thread (``services.sessions.Sessions.step_async``). The event loop is the server's busiest
GIL holder under many clients, so its cost per hand-off is time no batch can use. This compares
Starlette's ``run_in_threadpool`` (anyio's worker threads) with ``loop.run_in_executor`` on a
plain ``ThreadPoolExecutor`` (what the sessions use), for a call that does nothing, alternately in
one run: wall and CPU microseconds per hand-off, and their ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _nothing(x):
    return x


async def _measure(n: int, rounds: int) -> None:
    from starlette.concurrency import run_in_threadpool

    from hardware import cpu_model

    loop = asyncio.get_running_loop()
    pool = ThreadPoolExecutor(max_workers=64)
    ways = {"run_in_threadpool (anyio)": lambda: run_in_threadpool(_nothing, 1),
            "loop.run_in_executor (ThreadPoolExecutor)": lambda: loop.run_in_executor(pool, _nothing, 1)}
    print(f"# step hand-off: {cpu_model()}, {os.cpu_count()} cores; {n} hand-offs per way and round")
    print("| round | way | wall us | CPU us |\n|---|---|---|---|")
    totals = {name: [0.0, 0.0] for name in ways}
    for r in range(rounds):
        for name, call in ways.items():
            c0, t0 = time.process_time(), time.perf_counter()
            for _ in range(n):
                await call()
            wall, cpu = (time.perf_counter() - t0) / n * 1e6, (time.process_time() - c0) / n * 1e6
            totals[name][0] += wall
            totals[name][1] += cpu
            print(f"| {r} | {name} | {wall:.1f} | {cpu:.1f} |")
    (a_wall, a_cpu), (b_wall, b_cpu) = totals.values()
    print(f"\nanyio / executor over all rounds: wall {a_wall / b_wall:.2f}x, CPU {a_cpu / b_cpu:.2f}x")
    pool.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3000, help="hand-offs per way and round")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    asyncio.run(_measure(args.n, args.rounds))


if __name__ == "__main__":
    main()
