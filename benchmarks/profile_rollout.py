"""Where a rollout worker's time goes: ms per env step in each part of `corridor rollout`'s loop.

    python benchmarks/profile_rollout.py --policy NAME [--processes 2] [--envs 8] [--steps 3000]
                                         [--inference exact|fast] [--codec zstd]

Each of ``--processes`` processes (the rollout's actors, so the cores are shared as in a real
rollout) runs the real :class:`~workers.rollout_worker.RolloutWorker` with one torch thread, the
exported expert and E envs, first for a warm-up (not counted), then for ``--steps`` env steps. Timers
wrap the real code (the profile's own wrappers; nothing in the package is instrumented):

* env: ViZDoom's engine (``make_action``: the tics, the render, the IPC to its process), the frame
  (``get_state`` and the resize), the rest of ``env.step``;
* policy: observation normalisation, conv, Linear (fc), GRU, heads, the rest of the forward
  (activations, casts), action sampling, the rest of ``act``;
* episodes: buffers and copies in ``BatchedEpisodes.step`` (all of ``step`` but the env and the policy);
* shards: ``add_episode`` (compression) and ``close`` (flush, SHA-256).

Ray and its IPC are measured apart (``--ray-steps``): the CPU ms per env step of the actors, their
engines, the driver and Ray's own processes (GCS, raylet, agents) during a real ``roll_out``, in
its steady state. The other figures are ms of wall time per env step in each process.
"""

from __future__ import annotations

import argparse
import collections
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import psutil


class Timers:
    """Named wall-clock totals; ``wrap`` times a callable, nested timers subtract from their parent."""

    def __init__(self):
        self.total = collections.defaultdict(float)
        self._stack: list[list] = []

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            frame = [name, time.perf_counter(), 0.0]  # name, start, time spent in nested timers
            self._stack.append(frame)
            try:
                return fn(*args, **kwargs)
            finally:
                self._stack.pop()
                spent = time.perf_counter() - frame[1]
                self.total[name] += spent - frame[2]  # self time
                if self._stack:
                    self._stack[-1][2] += spent
        return timed

    def reset(self) -> None:
        self.total.clear()


class _TimedGame:
    """A ViZDoom game whose ``make_action`` and ``get_state`` are timed (pybind methods cannot be patched)."""

    def __init__(self, game, timers: Timers):
        self._game = game
        self.make_action = timers.wrap("env: engine (make_action)", game.make_action)
        self.get_state = timers.wrap("env: frame (get_state + resize)", game.get_state)

    def __getattr__(self, name):
        return getattr(self._game, name)


def _hook_module(module, name: str, timers: Timers) -> None:
    module.forward = timers.wrap(name, module.forward)


def _instrument(worker, timers: Timers) -> None:
    import workers.doom
    from datasets.writer import ShardWriter

    episodes = worker.episodes
    for env in episodes.envs:
        env._game = _TimedGame(env._game, timers)
        env.step = timers.wrap("env: rest of step", env.step)
        env.reset = timers.wrap("env: reset (new episode)", env.reset)
    resize = workers.doom.preprocess_frame
    workers.doom.preprocess_frame = timers.wrap("env: frame (get_state + resize)", resize)
    policy = episodes.policy
    net = policy.net
    if hasattr(net, "normalize"):  # the exact net: its normaliser is a method of its own
        net.normalize = timers.wrap("policy: normalise obs", net.normalize)
    else:  # the fast net normalises inline: counted in "rest of forward"
        pass
    _hook_module(net.conv, "policy: conv", timers)
    _hook_module(net.fc, "policy: linear (fc)", timers)
    for part in ("gru", "gru_ih", "gru_hh"):
        if hasattr(net, part):
            _hook_module(getattr(net, part), "policy: GRU", timers)
    _hook_module(net.logits, "policy: heads", timers)
    _hook_module(net.value, "policy: heads", timers)
    net.forward = timers.wrap("policy: rest of forward", net.forward)
    for sampler in ("_sample_exact", "_sample_fast"):
        setattr(policy, sampler, timers.wrap("policy: action sampling", getattr(policy, sampler)))
    policy.act = timers.wrap("policy: rest of act", policy.act)
    episodes.step = timers.wrap("episodes: buffers, copies", episodes.step)
    ShardWriter.add_episode = timers.wrap("shards: add_episode (compression)", ShardWriter.add_episode)
    ShardWriter.close = timers.wrap("shards: close (flush, sha256)", ShardWriter.close)


def _profile_process(index: int, policy: str, envs: int, steps: int, warmup: int, inference: str, codec: str, out) -> None:
    from workers.appo_policy import resolve_inference
    from workers.policy_registry import PolicyRegistry
    from workers.rollout_worker import PolicySpec, RolloutWorker

    reg = PolicyRegistry()
    spec = PolicySpec(policy, reg.policy_bytes(policy), reg.card(policy)["sha256"], inference=resolve_inference(inference))
    with tempfile.TemporaryDirectory() as tmp:
        worker = RolloutWorker(tmp, index, 0, spec, envs, 0, 10**9, codec, None, 20_000, pin_core=True)  # as a Ray actor: a core of its own
        timers = Timers()
        _instrument(worker, timers)
        worker.run_chunk(max(1, warmup // envs))
        timers.reset()
        t = time.perf_counter()
        n_calls = max(1, steps // envs)
        worker.run_chunk(n_calls)
        wall = time.perf_counter() - t
        out.put((dict(timers.total), wall, n_calls * envs))  # before finish(): its close is not in the wall time
        worker.finish()


def profile(policy: str, processes: int, envs: int, steps: int, warmup: int, inference: str, codec: str):
    q = mp.Queue()
    procs = [mp.Process(target=_profile_process, args=(i, policy, envs, steps, warmup, inference, codec, q)) for i in range(processes)]
    for p in procs:
        p.start()
    results = [q.get() for _ in procs]
    for p in procs:
        p.join()
    totals: dict[str, float] = collections.defaultdict(float)
    wall = sum(r[1] for r in results)
    n = sum(r[2] for r in results)
    for r in results:
        for k, v in r[0].items():
            totals[k] += v
    return totals, wall, n


def ray_overhead(policy: str, workers: int, envs: int, steps: int, inference: str) -> dict:
    """CPU ms per env step of the actors, their engines, the driver and Ray's own processes, during a
    real roll_out, between the progress reports at 20% and at 90% of its steps (at its end the
    actors and engines are gone, and the report names no actors)."""
    from workers.rollout import RolloutConfig, roll_out

    me = psutil.Process()
    samples: list[tuple[float, int, dict[int, tuple[str, float]]]] = []
    actors: set[int] = set()

    def cpu_of_tree() -> dict[int, tuple[str, float]]:
        cpu = {}
        for p in [me, *me.children(recursive=True)]:
            try:
                t = p.cpu_times()
                cpu[p.pid] = (p.name(), t.user + t.system)
            except psutil.Error:
                pass
        return cpu

    def on_progress(p) -> None:
        samples.append((time.perf_counter(), p.steps_written, cpu_of_tree()))
        actors.update(p.worker_pids.values())

    with tempfile.TemporaryDirectory() as tmp:
        roll_out(RolloutConfig(out=Path(tmp) / "r", steps=steps, policy=policy, workers=workers, envs_per_worker=envs,
                               inference=inference), on_progress)
    (t0, s0, c0) = next(x for x in samples if x[1] >= 0.2 * steps)
    (t1, s1, c1) = [x for x in samples if x[1] <= 0.9 * steps][-1]
    by_kind: dict[str, float] = collections.defaultdict(float)
    for pid, (name, cpu) in c1.items():
        if pid not in c0:
            continue
        if pid in actors:
            kind = "actors"
        elif "vizdoom" in name:
            kind = "engines (vizdoom)"
        elif pid == me.pid:
            kind = "driver (coordinator)"
        else:
            kind = "ray daemons"
        by_kind[kind] += cpu - c0[pid][1]
    steps_done = s1 - s0
    return {k: v / steps_done * 1e3 for k, v in by_kind.items()} | {"steps/s": steps_done / (t1 - t0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="exported policy name (see `corridor policies`)")
    parser.add_argument("--processes", type=int, default=2, help="profiled workers at once (as the rollout's actors)")
    parser.add_argument("--envs", type=int, default=8, help="envs per worker")
    parser.add_argument("--steps", type=int, default=3000, help="profiled env steps per process")
    parser.add_argument("--warmup", type=int, default=400, help="env steps per process before timing")
    parser.add_argument("--inference", default="exact", choices=("exact", "fast"))
    parser.add_argument("--codec", default="zstd")
    parser.add_argument("--ray-steps", type=int, default=6000, help="steps of the Ray measurement (0: skip it)")
    args = parser.parse_args()
    from hardware import cpu_model, native_cpu_bf16

    totals, wall, n = profile(args.policy, args.processes, args.envs, args.steps, args.warmup, args.inference, args.codec)
    print(f"# rollout profile: {cpu_model()} ({psutil.cpu_count()} cores, bf16 native: {native_cpu_bf16()[0]}); "
          f"{args.processes} processes x {args.envs} envs, policy {args.policy}, inference {args.inference}, codec {args.codec}, "
          f"1 torch thread each; {n} env steps")
    print(f"{'part':42s} {'ms/step':>8s} {'share':>6s}")
    groups: dict[str, float] = collections.defaultdict(float)
    for name, seconds in sorted(totals.items(), key=lambda kv: kv[0]):
        print(f"{name:42s} {seconds / n * 1e3:8.4f} {seconds / wall:6.1%}")
        groups[name.split(":")[0]] += seconds
    accounted = sum(totals.values())
    print(f"{'other (the worker loop)':42s} {(wall - accounted) / n * 1e3:8.4f} {(wall - accounted) / wall:6.1%}")
    print(f"{'total (per process)':42s} {wall / n * 1e3:8.4f}   -> {n / wall * args.processes:.0f} steps/s in all")
    print("by group: " + ", ".join(f"{g} {s / n * 1e3:.3f} ms ({s / wall:.0%})" for g, s in groups.items()))
    if args.ray_steps:
        ray = ray_overhead(args.policy, args.processes, args.envs, args.ray_steps, args.inference)
        rate = ray.pop("steps/s")
        print(f"Ray roll_out ({args.processes} actors x {args.envs} envs, {args.inference}): {rate:.0f} steps/s; CPU ms per env step: "
              + ", ".join(f"{k} {v:.3f}" for k, v in sorted(ray.items())))


if __name__ == "__main__":
    main()
