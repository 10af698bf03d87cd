"""``corridor rollout``: play whole episodes with a policy on Ray actors into a sharded dataset."""

from __future__ import annotations

import signal
import threading
from typing import Annotated, Optional

import typer

from datasets.schema import DEFAULT_CODEC
from services.cli.options import Codec, Greedy, InferenceMode, NewDataset, RayAddress, Registry, fail, floats
from services.errors import message

app = typer.Typer()


@app.command("rollout")
def rollout(
    out: NewDataset,
    steps: Annotated[int, typer.Option(help="stop once this many steps of whole episodes are committed")],
    policy: Annotated[str, typer.Option(help="'random' or an exported policy name (see `corridor policies`)")] = "random",
    workers: Annotated[int, typer.Option(help="Ray rollout actors (0: one worker in this process, no Ray)")] = 2,
    envs_per_worker: Annotated[int, typer.Option(help="environments per worker, batched inference")] = 4,
    seed: Annotated[int, typer.Option(help="job seed (fixes every episode)")] = 0,
    greedy: Greedy = False,
    temperature: Annotated[float, typer.Option(help="sampling temperature (logits / T)")] = 1.0,
    epsilon: Annotated[float, typer.Option(help="probability of replacing each sub-action by a random one")] = 0.0,
    episode_epsilons: Annotated[Optional[str], typer.Option(help="per-episode epsilon drawn from these, e.g. 0,0.25,0.5,1")] = None,
    codec: Annotated[Codec, typer.Option(help="observation compression")] = DEFAULT_CODEC,
    shard_steps: Annotated[int, typer.Option(help="steps per shard file")] = 20_000,
    inference: Annotated[InferenceMode, typer.Option(help="the expert's numerics: exact (fp32; a recipe replays byte for byte) or fast "
                                                "(bf16 where the CPU runs it natively: other actions, recorded in the manifest)")] = "exact",
    address: RayAddress = None,
    registry: Registry = None,
) -> None:
    """Play whole episodes with a policy on Ray actors and write them into a sharded dataset."""
    # lazy
    from datasets import DatasetError, DatasetExists, DatasetWriter
    from training.progress import progress_bar
    from workers.policy_registry import PolicyRegistry
    from workers.rollout_config import RolloutConfig

    try:
        config = RolloutConfig.from_knobs(
            out=out, steps=steps, policy=policy, workers=workers, envs_per_worker=envs_per_worker, seed=seed,
            codec=codec, shard_steps=shard_steps, address=address, inference=inference, greedy=greedy, temperature=temperature,
            epsilon=epsilon, episode_epsilons=floats(episode_epsilons, "--episode-epsilons"),
        )
        DatasetWriter.check_new(out)  # a file, a dataset or a training run there: before Ray, the policy or a progress bar
        reg = PolicyRegistry(registry)
        if policy != "random":
            reg.load_net(policy)  # unknown, malformed or altered policies fail here, before any work starts
    except (ValueError, KeyError, OSError) as exc:
        fail(message(exc), 2)
    except DatasetExists as exc:
        fail(f"--out {exc}", 2)
    from workers.rollout import roll_out  # lazy: Ray and ViZDoom, once the request is known to be good

    bar = progress_bar(steps)

    def on_progress(progress) -> None:
        bar.update(min(progress.steps_written, steps) - bar.n)
        # the bar counts steps written, and says their rate; committed ones (whole shards in the manifest) follow
        bar.set_postfix(written=progress.steps_written, committed=progress.steps, episodes=progress.episodes,
                        mean_return=f"{progress.mean_return:.2f}")

    stop, received = threading.Event(), []

    def stop_cleanly(signum, _frame) -> None:  # Ctrl-C or SIGTERM: commit the whole episodes written, then exit
        received.append(signum)
        stop.set()

    previous = {sig: signal.signal(sig, stop_cleanly) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = roll_out(config, on_progress, stop, registry=reg)
    except ConnectionError as exc:  # --address: no cluster answers there
        fail(str(exc), 2)
    except DatasetExists as exc:  # --out: one made there since it was checked
        fail(f"--out {exc}", 2)
    except DatasetError as exc:
        fail(str(exc))
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bar.close()
    if result.cancelled:
        fail(f"interrupted: {result.episodes} whole episodes ({result.steps} steps) are committed in {out}", 128 + int(received[0]))
    typer.echo(f"wrote {result.episodes} episodes, {result.steps} steps in {result.shards} shards to {out} "
               f"(mean return {result.mean_return:.3f}, {result.restarts} worker restarts)")
