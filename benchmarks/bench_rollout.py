"""Rollout benchmark: raw env stepping, `corridor rollout` with the exported expert, and Sample
Factory's own sampler, in one run on the same cores, so the ratios compare.

    python benchmarks/bench_rollout.py --policy NAME [--workers 2] [--envs 8] [--steps 40000]
                                       [--inference exact,fast] [--fast-envs 16] [--sf-seconds 40]

Figures, each in steady state (start-up excluded):
* raw env steps/s: W processes stepping random actions (no policy, no writing), each on a core of
  its own as the rollout's actors are, measured before and after the rollouts; the ratios use their
  mean. Once with 1 env per process (the ratios' reference) and once with E envs stepped
  round-robin, as an actor steps them (more engines per core cost more per step: their caches compete);
* rollout steps/s: `roll_out` (W Ray actors x E envs, one batched policy call per step, zstd-3
  shards) in each inference mode, and the fast one again with ``--fast-envs`` envs per worker,
  between the progress reports at 20% and at 90% of the steps (Ray is started once, before, and not
  counted); beside it, the share of the cores that its processes (actors, engines, Ray) kept busy;
* Sample Factory: its sampling-only path (``SyncSamplingAPI``, as in its ``sf_examples/sampler``
  example) on the same scenario, W rollout workers x E envs (double-buffered: 2 splits), one
  inference worker, the same network (convnet_simple, GRU 512) with the expert's weights, 1 torch
  thread per process as Sample Factory sets it; agent steps/s (x4 = frames/s);
* PSS per rollout actor (median and max of samples taken during each rollout while all its actors
  run; apart, a survivor's once another actor has exited);
* shard writing: one core's ms per step to write the rollout's own episodes again with its codec;
* the ceiling: core time per step of the engines at E envs per process, plus the policy at the
  matmul peak measured here (bf16 where the CPU runs it natively, fp32 elsewhere), plus the shard
  writing; as a ratio to raw stepping (1 env), the most a rollout that writes its shards can reach.

Where a rollout step's time goes (env, each part of the policy, sampling, shard writing, Ray):
``benchmarks/profile_rollout.py``.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

POLICY_FLOP_PER_STEP = 21.3e6  # conv 15.5M + fc 2.4M + GRU 3.1M + heads, multiply-adds x 2


def _raw_worker(seconds: float, seed: int, envs: int, claims: str, out) -> None:
    """Random actions on ``envs`` engines stepped round-robin in one process, as a rollout actor steps its
    envs: on a core of its own, with its engines, as an actor claims one (``claims``: this run's claims)."""
    from workers.cores import claim_a_core
    from workers.doom import ACTION_NVEC, DeadlyCorridor

    claim_a_core(Path(claims))
    games = [DeadlyCorridor() for _ in range(envs)]
    rng = np.random.default_rng(seed)
    for i, env in enumerate(games):
        env.reset(seed=seed * 1000 + i)

    def run(duration: float) -> tuple[int, float]:
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < duration:
            for env in games:
                _, _, term, trunc, _ = env.step(rng.integers(0, ACTION_NVEC))
                n += 1
                if term or trunc:
                    env.reset()
        return n, time.perf_counter() - t

    run(min(2.0, seconds / 5))  # warm-up: the engines' start and first episodes
    n, dt = run(seconds)
    out.put(n / dt)
    for env in games:
        env.close()


def raw_env_steps_per_second(processes: int, seconds: float, envs: int = 1) -> float:
    q = mp.Queue()
    claims = tempfile.mkdtemp(prefix="raw-claims-")
    procs = [mp.Process(target=_raw_worker, args=(seconds, i, envs, claims, q)) for i in range(processes)]
    for p in procs:
        p.start()
    rates = [q.get() for _ in procs]
    for p in procs:
        p.join()
    shutil.rmtree(claims, ignore_errors=True)
    return sum(rates)


def shard_writing_ms_per_step(dataset: Path, steps: int = 3000) -> tuple[float, str]:
    """One core's ms per step to write the frames of a rollout's own dataset again, whole episodes into
    a shard with the dataset's codec (what an actor's ``add_episode`` does for every step), and the codec."""
    import torch

    from datasets import TrajectoryDataset
    from datasets.writer import EpisodeBuffer, ShardWriter

    torch.set_num_threads(1)
    ds = TrajectoryDataset.open(dataset)
    codec = ds.manifest.codec
    episodes = []
    for ep in ds.iter_episodes():
        episodes.append(ep)
        if sum(len(e.actions) for e in episodes) >= steps:
            break
    buffers = []
    for ep in episodes:
        buf = EpisodeBuffer(seed=ep.seed, policy_id=ep.policy_id)
        n = len(ep)
        for t in range(n):
            last = t == n - 1
            buf.add(ep.obs[t], ep.actions[t], float(ep.rewards[t]), ep.final_obs if last else ep.obs[t + 1],
                    bool(ep.terminated[t]), bool(ep.truncated[t]))
        buffers.append(buf)
    with tempfile.TemporaryDirectory() as tmp:
        writer = ShardWriter(Path(tmp), 0, codec["name"], codec["level"])
        t = time.perf_counter()
        for buf in buffers:
            writer.add_episode(buf)
        writer.close()
        dt = time.perf_counter() - t
    return 1e3 * dt / sum(len(b) for b in buffers), f"{codec['name']}-{codec['level']}" if codec["level"] is not None else codec["name"]


def _tree_cpu_seconds() -> float:
    """CPU seconds used so far by this process and all its descendants (Ray's, the actors, the engines)."""
    total = 0.0
    me = psutil.Process()
    for p in [me, *me.children(recursive=True)]:
        try:
            t = p.cpu_times()
            total += t.user + t.system + t.children_user + t.children_system
        except psutil.Error:
            pass
    return total


def rollout(policy: str, workers: int, envs: int, steps: int, inference: str, tmp: Path) -> dict:
    """`roll_out` in steady state: steps/s, the share of the cores its processes used, and PSS
    samples (MB) of its actors, taken every 0.25 s from another thread (mid-chunk too).

    The samples taken once an actor has exited go apart (``pss_after_exit``): the pages it shared
    with the others (torch's and Ray's libraries) then count whole to each survivor, whose PSS rises
    by ~30 MB while its RSS stays (measured: 282 -> 313 MB PSS, 397 -> 397 MB RSS); that is the PSS
    of an actor that runs alone, not memory that the rollout took."""
    from workers.rollout import RolloutConfig, roll_out

    reports: list[tuple[float, int, float]] = []
    pids: set[int] = set()
    pss: list[float] = []
    pss_after_exit: list[float] = []
    done = threading.Event()

    def on_progress(p) -> None:
        reports.append((time.perf_counter(), p.steps_written, _tree_cpu_seconds()))
        pids.update(p.worker_pids.values())

    def sample_memory() -> None:
        exited = False
        while not done.wait(0.25):
            taken = []
            for pid in list(pids):
                try:
                    taken.append(psutil.Process(pid).memory_full_info().pss / 2**20)
                except psutil.Error:  # gone: from now on every sample is a survivor's
                    exited = True
            (pss_after_exit if exited else pss).extend(taken)

    sampler = threading.Thread(target=sample_memory, daemon=True)
    sampler.start()
    try:
        roll_out(RolloutConfig(out=tmp / f"rollout-{inference}-{envs}", steps=steps, policy=policy, workers=workers,
                               envs_per_worker=envs, inference=inference), on_progress)
    finally:
        done.set()
        sampler.join()
    start = next(r for r in reports if r[1] >= 0.2 * steps)
    end = [r for r in reports if r[1] <= 0.9 * steps][-1]
    wall = end[0] - start[0]
    return {"sps": (end[1] - start[1]) / wall, "cpu_share": (end[2] - start[2]) / (wall * psutil.cpu_count()), "pss": pss,
            "pss_after_exit": pss_after_exit}


def _expert_in_sample_factory_layout(model, policy: str) -> dict:
    """The exported expert's weights in Sample Factory's actor-critic state dict."""
    from workers.appo_policy import SF_TO_CORRIDOR
    from workers.policy_registry import PolicyRegistry

    net, _ = PolicyRegistry().load_net(policy)
    ours = net.state_dict()
    state = model.state_dict()
    for theirs, name in SF_TO_CORRIDOR.items():
        state[theirs] = ours[name].to(state[theirs].dtype)
    return state


def sample_factory_sampler(policy: str, workers: int, envs: int, seconds: float, tmp: Path) -> float:
    """Steady-state agent steps/s of Sample Factory's sampling-only path."""
    import gymnasium as gym
    import torch
    from sample_factory.algo.sampling.simplified_sampling_api import SyncSamplingAPI
    from sample_factory.algo.utils.env_info import obtain_env_info_in_a_separate_process
    from sample_factory.algo.utils.rl_utils import samples_per_trajectory
    from sample_factory.model.actor_critic import create_actor_critic
    from sf_examples.vizdoom.train_vizdoom import parse_vizdoom_cfg, register_vizdoom_components

    from datasets.schema import ACTION_NVEC, OBS_SHAPE
    from workers.env import SF_ENV_NAME

    from sample_factory.utils.utils import log

    log.setLevel(logging.WARNING)
    register_vizdoom_components()
    cfg = parse_vizdoom_cfg(argv=[f"--env={SF_ENV_NAME}", "--experiment=bench_sampler", f"--train_dir={tmp / 'sf'}",
                                  f"--num_workers={workers}", f"--num_envs_per_worker={envs}", "--worker_num_splits=2",
                                  "--device=cpu", "--with_wandb=False", "--decorrelate_envs_on_one_worker=False"])
    env_info = obtain_env_info_in_a_separate_process(cfg)
    model = create_actor_critic(cfg, gym.spaces.Dict({"obs": gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8)}),
                                gym.spaces.Tuple([gym.spaces.Discrete(n) for n in ACTION_NVEC]))
    state = _expert_in_sample_factory_layout(model, policy)
    sampler = SyncSamplingAPI(cfg, env_info)
    sampler.start({0: (0, state, torch.device("cpu"), 0)})
    marks: list[tuple[float, int]] = []
    sampled, t0 = 0, time.perf_counter()
    try:
        while time.perf_counter() - t0 < seconds:
            traj = sampler.get_trajectories_sync()
            if traj is None:
                break
            sampled += samples_per_trajectory(traj)
            marks.append((time.perf_counter(), sampled))
    finally:
        sampler.stop()
    start = next(m for m in marks if m[0] - t0 >= 0.3 * seconds)  # its start-up and first rollouts excluded
    end = marks[-1]
    return (end[1] - start[1]) / (end[0] - start[0])


def matmul_peak_gflops(bf16: bool) -> float:
    """One thread's matmul rate (GFLOP/s) on a 1024^3 product, the dtype the fast path would use."""
    import torch

    torch.set_num_threads(1)
    dtype = torch.bfloat16 if bf16 else torch.float32
    a, b = torch.randn(1024, 1024, dtype=dtype), torch.randn(1024, 1024, dtype=dtype)
    for _ in range(3):
        a @ b
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < 1.0:
        a @ b
        n += 1
    return 2 * 1024**3 * n / (time.perf_counter() - t) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="exported policy name (see `corridor policies`)")
    parser.add_argument("--workers", type=int, default=2, help="rollout actors (and raw-stepping processes, and Sample Factory workers)")
    parser.add_argument("--envs", type=int, default=8, help="envs per worker (even: Sample Factory splits them in two)")
    parser.add_argument("--steps", type=int, default=40_000, help="steps of each rollout (its 20-90%% window is the steady state: "
                        "with 16k steps that window was a few progress reports, and runs spread by +-20%%)")
    parser.add_argument("--inference", default="exact,fast", help="comma-separated rollout inference modes to measure")
    parser.add_argument("--fast-envs", type=int, default=16, help="also the fast path with this many envs per worker (0: not)")
    parser.add_argument("--raw-seconds", type=float, default=12)
    parser.add_argument("--sf-seconds", type=float, default=40, help="0: skip Sample Factory")
    args = parser.parse_args()
    if args.envs % 2:
        parser.error(f"--envs must be even (Sample Factory's double-buffered sampler splits them in two), got {args.envs}")
    from hardware import cpu_model, native_cpu_bf16
    from workers.rollout import ensure_ray

    modes = [m for m in args.inference.split(",") if m]
    native, why = native_cpu_bf16()
    W, E = args.workers, args.envs
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        raw_before = raw_env_steps_per_second(W, args.raw_seconds)
        raw_e_before = raw_env_steps_per_second(W, args.raw_seconds, E)
        import ray

        ensure_ray()
        try:
            runs = [(m, E) for m in modes] + ([("fast", args.fast_envs)] if args.fast_envs and args.fast_envs != E else [])
            rollouts = {(m, e): rollout(args.policy, W, e, args.steps, m, tmp) for m, e in runs}
        finally:
            ray.shutdown()
        write_ms, codec = shard_writing_ms_per_step(tmp / f"rollout-{runs[0][0]}-{runs[0][1]}")
        sf = sample_factory_sampler(args.policy, W, E, args.sf_seconds, tmp) if args.sf_seconds else None
        raw_e_after = raw_env_steps_per_second(W, args.raw_seconds, E)
        raw_after = raw_env_steps_per_second(W, args.raw_seconds)
    raw, raw_e = (raw_before + raw_after) / 2, (raw_e_before + raw_e_after) / 2
    peak = matmul_peak_gflops(native)
    policy_ms = 1e3 * POLICY_FLOP_PER_STEP / (peak * 1e9)  # per step, one core
    # core-ms per step, the W cores busy: the engines stepped as an actor steps them, the policy at the peak, the writing
    ceiling = W / (W / raw_e + (policy_ms + write_ms) / 1e3)
    print(f"# rollout benchmark: {cpu_model()}, {psutil.cpu_count()} cores ({why}); {W} workers x {E} envs, policy {args.policy}")
    print(f"raw env steps/s ({W} processes x 1 env, a core each, random actions, no policy, no writing) {raw:8.0f}   "
          f"(before {raw_before:.0f}, after {raw_after:.0f}): the ratios' reference")
    print(f"raw env steps/s ({W} processes x {E} envs round-robin, as an actor steps them)       {raw_e:8.0f}   "
          f"(before {raw_e_before:.0f}, after {raw_e_after:.0f}), ratio to raw {raw_e / raw:.2f}")
    for (m, e), r in rollouts.items():
        pss_text = (f"PSS per actor while all run: median {np.median(r['pss']):.0f} MB, max {np.max(r['pss']):.0f} MB"
                    if r["pss"] else "PSS not sampled")
        if r["pss_after_exit"]:
            pss_text += f" (a survivor once another actor exited, its shared pages now its own: max {np.max(r['pss_after_exit']):.0f} MB)"
        print(f"rollout steps/s (expert, inference {m:5s}, {W} Ray actors x {e:2d} envs, {codec} shards) {r['sps']:8.0f}   "
              f"ratio to raw {r['sps'] / raw:.2f}   cores busy {r['cpu_share']:.0%}   {pss_text}")
    if args.sf_seconds:
        print(f"Sample Factory sampler (SyncSamplingAPI: {W} workers x {E} envs, 2 splits, 1 inference worker, expert weights)"
              f" {sf:8.0f} agent steps/s = {4 * sf:.0f} frames/s; corridor on the same cores: "
              + ", ".join(f"{m} x{e} {r['sps'] / sf:.2f}x" for (m, e), r in rollouts.items()))
    print(f"shard writing ({codec}, whole episodes of the rollout's own frames, 1 core): {write_ms:.3f} ms/step")
    print(f"ceiling: the engines at {E} envs per process ({1e3 * W / raw_e:.3f} core-ms/step) + the policy's "
          f"{POLICY_FLOP_PER_STEP / 1e6:.1f} MFLOP/step at the measured {'bf16' if native else 'fp32'} matmul peak "
          f"{peak:.0f} GFLOP/s/core ({policy_ms:.3f} ms) + the shard writing ({write_ms:.3f} ms) -> {ceiling:.0f} steps/s, "
          f"ratio to raw {ceiling / raw:.2f} (without the writing: {W / (W / raw_e + policy_ms / 1e3) / raw:.2f})")


if __name__ == "__main__":
    main()
