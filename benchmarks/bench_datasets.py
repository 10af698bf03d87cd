"""Foundation benchmark: env stepping vs stepping + shard writing, write MB/s per codec, window reads.

Prints figures measured in one run on the same core, so the ratios are comparable even on a
noisy shared machine. Run: ``make bench`` (or ``python benchmarks/bench_datasets.py --steps 3000``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


from datasets import ContextWindowSampler, DatasetWriter, TrajectoryDataset
from datasets.schema import STEP_NBYTES
from workers.episodes import RandomBatchedPolicy, record_episodes


def collect(steps: int):
    """Real episodes (random policy) totalling at least ``steps``, and the raw env steps/s."""
    t = time.perf_counter()
    episodes = record_episodes(max(1, steps // 60), RandomBatchedPolicy(0), seed=0)
    while sum(len(e) for e in episodes) < steps:
        episodes += record_episodes(10, RandomBatchedPolicy(len(episodes)), seed=len(episodes))
    dt = time.perf_counter() - t
    return episodes, sum(len(e) for e in episodes) / dt


def write(directory: Path, episodes, codec: str) -> tuple[float, Path]:
    w = DatasetWriter.create(directory, env={"id": "bench"}, policy={"id": "random"}, seeds={}, codec=codec)
    t = time.perf_counter()
    s = w.shard_writer(0)
    for ep in episodes:
        s.add_episode(ep)
    w.commit(s.close())
    return time.perf_counter() - t, directory


def windows_per_second(directory: Path, in_memory: bool, seconds: float = 3.0) -> float:
    with TrajectoryDataset.open(directory) as ds:
        sampler = ContextWindowSampler(ds, 60, batch_size=1, mode="dt-atari", seed=0, in_memory=in_memory)
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < seconds:
            sampler.sample()
            n += 1
        return n / (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    os.sched_setaffinity(0, {0})  # one core, as the figures are quoted
    print(f"# corridor foundation benchmark, {args.steps} real Deadly Corridor steps, 1 core")
    episodes, raw_sps = collect(args.steps)
    n = sum(len(e) for e in episodes)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # stepping + writing, end to end, zstd
        w = DatasetWriter.create(tmp / "e2e", env={"id": "bench"}, policy={"id": "random"}, seeds={})
        s = w.shard_writer(0)
        t = time.perf_counter()
        for ep in record_episodes(len(episodes), RandomBatchedPolicy(1), seed=1):
            s.add_episode(ep)
        m = s.steps
        w.commit(s.close())
        e2e_sps = m / (time.perf_counter() - t)
        print(f"env steps/s (random actions)        {raw_sps:9.0f}")
        print(f"env + zstd shard write steps/s      {e2e_sps:9.0f}   ratio {e2e_sps / raw_sps:.2f}")
        print()
        print(f"{'codec':6s} {'write MB/s':>10s} {'ratio':>6s} {'windows/s stream':>17s} {'windows/s memory':>17s}")
        for codec in ("none", "lz4", "zstd", "gzip"):
            dt, d = write(tmp / codec, episodes, codec)
            size = sum(p.stat().st_size for p in d.glob("shard-*.h5"))
            raw = n * STEP_NBYTES
            stream = windows_per_second(d, in_memory=False)
            memory = windows_per_second(d, in_memory=True) if codec == "zstd" else float("nan")
            print(f"{codec:6s} {raw / dt / 1e6:10.1f} {raw / size:6.2f} {stream:17.0f} {memory:17.0f}")


if __name__ == "__main__":
    main()
