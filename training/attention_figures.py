"""Attention analysis of played episodes and its figures (thesis Figures 6.11-6.24), for
``corridor attention`` and analysis jobs.

For every step of every episode, the context the model acted on (its last K steps) goes through
the analysis forward pass of ``training.attention``; for the query that the action is read at
(the step's state token) this records, per layer, the value contributions by token type and, over
all layers, the attention rollout by token type (thesis Figures 6.11-6.13 and 6.15). For the last
context of each episode it keeps every layer's and head's weights over its last few steps as
labelled heatmaps (Figures 6.19-6.24). Each episode gets ``episode_<k>/analysis.json`` (the
numbers behind its figures) and three PNGs; ``summary.json`` holds the episode means, which
``compare`` sets side by side for several models.

The episodes are played by the caller's ``play`` (``workers.evaluation.evaluate``, so they are
the seeded episodes ``corridor eval --seed`` plays): training never imports the workers.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Callable

import numpy as np

SUMMARY = "summary.json"
SUMMARY_KEYS = ("model", "variant", "pe", "types", "value_contributions", "rollout")  # what `compare` reads of a summary


@dataclasses.dataclass(frozen=True)
class AttentionConfig:
    run_dir: Path
    """training run directory (model.pt, data.json)"""
    model: str
    """the name it is reported under"""
    out: Path
    """directory to write (must not exist, or be empty)"""
    target_rtg: float
    """initial return-to-go (already resolved from 'auto')"""
    episodes: int = 2
    seed: int = 0
    heatmap_steps: int = 4
    """steps of the last context shown in the heatmaps"""
    greedy: bool = True

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.heatmap_steps < 1:
            raise ValueError(f"heatmap-steps must be >= 1, got {self.heatmap_steps}")


def analyze_episode(model, frames: np.ndarray, actions: np.ndarray, rewards: np.ndarray, target: float, heatmap_steps: int) -> dict:
    """The analysis of one played episode (see the module docstring)."""
    import torch

    from training.attention import analysis_forward, by_type, rollout, token_labels, token_types, type_index, value_contributions

    cfg = model.cfg
    K, tps, n_types = cfg.context_len, cfg.tokens_per_step, len(token_types(cfg))
    with torch.inference_mode():
        states = model.encode_states(torch.from_numpy(frames)[None])  # (1, n, C), each frame once
    rtg = target - np.concatenate([[0.0], np.cumsum(rewards)[:-1]])  # before each step
    vc_by_step, rollout_by_step, heatmaps = [], [], None
    n = len(frames)
    for t in range(n):
        start = max(0, t - K + 1)
        a = actions[start : t + 1].copy()
        a[-1] = 0  # the action being chosen is not in the context
        _, weights, value_norms = analysis_forward(
            model, torch.tensor(rtg[start : t + 1], dtype=torch.float32)[None, :, None], None, torch.from_numpy(a)[None],
            torch.tensor([[start]]), states=states[:, start : t + 1])
        w, v = weights[:, 0].numpy(), value_norms[:, 0].numpy()  # (L, H, T, T), (L, H, T)
        T = w.shape[-1]
        types = type_index(cfg, T)
        vc_by_step.append(value_contributions(w, v, T - 1, types, n_types))
        rollout_by_step.append(by_type(rollout(w)[T - 1], types, n_types))
        if t == n - 1:
            steps = t + 1 - start
            h = min(heatmap_steps, steps)
            first = (steps - h) * tps
            heatmaps = {"labels": token_labels(cfg, start + steps - h, h), "weights": w[:, :, first:, first:]}
    return {
        "types": token_types(cfg),
        "timesteps": list(range(n)),
        "value_contributions": np.stack(vc_by_step),  # (n, L, n_types)
        "rollout": np.stack(rollout_by_step),  # (n, n_types)
        "heatmaps": heatmaps,
    }


def _rounded(x, digits: int = 4):
    return np.round(np.asarray(x, dtype=np.float64), digits).tolist()


def check_output_directory(out: Path) -> Path:
    """``out`` if an analysis or a comparison may be written there: a new or an empty directory (the
    figures never overwrite files written before). FileExistsError naming --out otherwise; the CLI
    asks it before any model is loaded or summary read."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out}: a file, not a directory; choose a new --out")
    if out.is_dir() and any(out.iterdir()):
        raise FileExistsError(f"--out {out}: not empty; choose a new --out")
    return out


def analyse(config: AttentionConfig, play: Callable[..., object]) -> dict:
    """Play ``episodes`` seeded episodes, analyse each, write the files; returns the summary.

    ``play(policy, episodes, seed=, num_envs=, record=)`` plays and records the episodes
    (``workers.evaluation.evaluate``): its result has ``recordings`` (each with ``obs``,
    ``actions``, ``rewards``), ``outcomes`` and ``seeds`` (the engine seeds), in episode order.
    """
    from training.attention import DISCARD_RATIO, token_types
    from training.dt_player import DecisionTransformerPolicy
    from training.train import load_model

    out = check_output_directory(config.out)
    model, cfg = load_model(Path(config.run_dir) / "model.pt")
    if model.windows != "dt-atari":  # the analysis's forward pass is the dt-atari window's (training.attention)
        raise ValueError(f"{config.run_dir}: trained on {model.windows} windows; the attention analysis reads dt-atari "
                         "contexts only (train with --sampler-mode dt-atari to analyse it)")
    if config.heatmap_steps > cfg.model.context_len:
        raise ValueError(f"heatmap-steps {config.heatmap_steps} is longer than the model's context of {cfg.model.context_len} steps")
    out.mkdir(parents=True, exist_ok=True)
    policy = DecisionTransformerPolicy(model, 1, config.target_rtg, greedy=config.greedy, seed=config.seed)
    played = play(policy, config.episodes, seed=config.seed, num_envs=1, record=config.episodes)
    episodes, vcs, rolls = [], [], []
    for k, (episode, outcome, engine_seed) in enumerate(zip(played.recordings, played.outcomes, played.seeds)):
        frames = np.stack(episode.obs)
        actions = np.stack(episode.actions).astype(np.int64)
        rewards = np.array(episode.rewards, np.float64)
        result = analyze_episode(model, frames, actions, rewards, config.target_rtg, config.heatmap_steps)
        record = {"episode": k, "engine_seed": int(engine_seed), "return": float(rewards.sum()), "length": len(rewards),
                  "outcome": outcome}
        folder = out / f"episode_{k:03d}"
        folder.mkdir()
        (folder / "analysis.json").write_text(json.dumps({
            **record, "model": config.model, "variant": cfg.model.variant, "pe": cfg.model.pe, "types": result["types"],
            "timesteps": result["timesteps"],
            "value_contributions": {"layout": "[timestep][layer][type]", "values": _rounded(result["value_contributions"])},
            "rollout": {"layout": "[timestep][type]", "discard_ratio": DISCARD_RATIO, "discard": "per row",
                        "residual": "0.5 W + 0.5 I", "values": _rounded(result["rollout"])},
            "heatmaps": {"layout": "[layer][head][query][key]", "labels": result["heatmaps"]["labels"],
                         "values": _rounded(result["heatmaps"]["weights"])},
        }))
        figures(result, folder, title=f"{config.model} ({cfg.model.variant}/{cfg.model.pe}), episode {k}")
        episodes.append(record)
        vcs.append(result["value_contributions"].mean(axis=0))
        rolls.append(result["rollout"].mean(axis=0))
    summary = {"model": config.model, "variant": cfg.model.variant, "pe": cfg.model.pe, "target_rtg": config.target_rtg,
               "seed": config.seed, "greedy": config.greedy, "types": token_types(cfg.model), "episodes": episodes,
               "value_contributions": {"layout": "[layer][type], mean over steps and episodes", "values": _rounded(np.mean(vcs, axis=0))},
               "rollout": {"layout": "[type], mean over steps and episodes", "values": _rounded(np.mean(rolls, axis=0))}}
    (out / SUMMARY).write_text(json.dumps(summary, indent=2))
    return summary


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _type_colours(types: list[str]) -> list:
    """One colour per token type, the same in every figure: rtg, state, then the action tokens."""
    import matplotlib

    palette = matplotlib.colormaps["tab10"].colors
    return [palette[j % len(palette)] for j in range(len(types))]


def figures(result: dict, folder: Path, title: str) -> None:
    """``value_contributions.png``, ``rollout.png`` and ``heatmaps.png`` of one analysed episode."""
    value_contributions_figure(result["value_contributions"], result["types"], folder / "value_contributions.png", title)
    rollout_figure(result["rollout"], result["types"], folder / "rollout.png", title)
    heatmaps_figure(result["heatmaps"]["weights"], result["heatmaps"]["labels"], result["types"], folder / "heatmaps.png", title)


def value_contributions_figure(vc: np.ndarray, types: list[str], path: Path, title: str) -> None:
    """One panel per layer: the share of each token type at the action's query, step by step
    (``vc`` (n, L, n_types)); the legend beside the panels, not over one."""
    plt = _plt()
    n, L, _ = vc.shape
    cols = min(L, 4)
    rows = -(-L // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols + 1.6, 2.8 * rows + 0.9), squeeze=False, sharex=True,
                             sharey=True, layout="constrained")
    for layer in range(L):
        ax = axes[layer // cols][layer % cols]
        ax.stackplot(np.arange(n), vc[:, layer, :].T, labels=types, colors=_type_colours(types))
        ax.set_title(f"layer {layer + 1}", fontsize=10)
        ax.set_ylim(0, 1)
        ax.set_xlim(0, max(n - 1, 1))
        ax.tick_params(labelsize=8)
    for ax in axes.flat[L:]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("share", fontsize=9)
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="outside right upper", fontsize=9, title="token type")
    fig.suptitle(f"value contributions by token type at the action's query\n{title}", fontsize=11)
    fig.supxlabel("episode step", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def rollout_figure(roll: np.ndarray, types: list[str], path: Path, title: str) -> None:
    """The attention rollout at the action's query by token type, step by step (``roll`` (n, n_types))."""
    from training.attention import DISCARD_RATIO

    plt = _plt()
    n = len(roll)
    fig, ax = plt.subplots(figsize=(8, 3.6), layout="constrained")
    for j, (name, colour) in enumerate(zip(types, _type_colours(types))):
        ax.plot(np.arange(n), roll[:, j], label=name, color=colour, linewidth=1.4)
    ax.set_xlabel("episode step", fontsize=9)
    ax.set_ylabel("rollout attribution", fontsize=9)
    ax.set_ylim(0, 1)
    ax.set_xlim(0, max(n - 1, 1))
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.3)
    fig.legend(loc="outside right upper", fontsize=9, title="token type")
    ax.set_title(f"attention rollout by token type (discard {DISCARD_RATIO:g} per row)\n{title}", fontsize=11)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def heatmaps_figure(maps: np.ndarray, labels: list[str], types: list[str], path: Path, title: str) -> None:
    """One panel per layer and head (``maps`` (L, H, T, T), the weights among the last steps'
    tokens): one colour scale for all panels (square root, so small weights show) with its colour
    bar, future keys greyed out, and the token labels coloured by token type with a legend below."""
    import matplotlib
    from matplotlib.patches import Patch

    plt = _plt()
    L, H, T, _ = maps.shape
    colours = _type_colours(types)
    label_colours = [colours[k % len(types)] for k in range(T)]  # the labels start at a step's rtg token
    vmax = max(float(maps.max()), 1e-6)
    norm = matplotlib.colors.PowerNorm(gamma=0.5, vmin=0.0, vmax=vmax)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#d9d9d9")
    future = np.triu(np.ones((T, T), dtype=bool), k=1)
    fontsize = max(5.5, min(9.0, 150 / T))
    panel = max(2.8, 0.2 * T)
    fig, axes = plt.subplots(L, H, figsize=(panel * H + 2.0, (panel + 0.3) * L + 2.2), squeeze=False, layout="constrained")
    for layer in range(L):
        for head in range(H):
            ax = axes[layer][head]
            image = ax.imshow(np.ma.masked_array(maps[layer, head], future), cmap=cmap, norm=norm, interpolation="nearest")
            ax.set_title(f"layer {layer + 1}, head {head + 1}", fontsize=10)
            ax.set_xticks(range(T), labels if layer == L - 1 else [], rotation=90, fontsize=fontsize)  # labels on the
            ax.set_yticks(range(T), labels if head == 0 else [], fontsize=fontsize)  # outer panels: one grid
            for tick, colour in zip(ax.get_xticklabels() + ax.get_yticklabels(), label_colours * 2):
                tick.set_color(colour)
            if head == 0:
                ax.set_ylabel("query", fontsize=9)
            if layer == L - 1:
                ax.set_xlabel("key", fontsize=9)
    bar = fig.colorbar(image, ax=axes, shrink=min(0.6, 3.0 / L + 0.2), pad=0.02)
    bar.set_label("attention weight (square-root scale)", fontsize=9)
    bar.ax.tick_params(labelsize=8)
    fig.legend(handles=[Patch(color=c, label=t) for t, c in zip(types, colours)], loc="outside lower center",
               ncol=len(types), fontsize=9, title="token type (label colour)")
    fig.suptitle(f"attention weights among the last context's last {T} tokens\n"
                 f"(their weights on earlier tokens are not shown)\n{title}", fontsize=11)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def compare(analyses: list[Path], out: Path) -> dict:
    """One figure per measure with the models of several analyses side by side (action tokens summed)."""
    out = check_output_directory(out)
    plt = _plt()
    summaries = []
    for d in analyses:
        path = Path(d) / SUMMARY
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not an analysis directory (write one with `corridor attention --out`)")
        try:
            summary = json.loads(path.read_text())
        except ValueError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc}); write the analysis again with `corridor attention --out`") from None
        missing = [k for k in SUMMARY_KEYS if k not in summary] if isinstance(summary, dict) else list(SUMMARY_KEYS)
        if missing:
            raise ValueError(f"{path}: lacks {', '.join(missing)}: not a summary written by `corridor attention`")
        summaries.append(summary)
    out.mkdir(parents=True, exist_ok=True)
    groups = ["rtg", "state", "actions"]

    def grouped(values: np.ndarray, types: list[str]) -> np.ndarray:  # [..., type] -> [..., rtg/state/actions]
        return np.stack([values[..., types.index("rtg")], values[..., types.index("state")],
                         values[..., [i for i, t in enumerate(types) if t.startswith("a")]].sum(axis=-1)], axis=-1)

    table = {}
    colours = _type_colours(groups)
    fig, axes = plt.subplots(1, len(summaries), figsize=(3.6 * len(summaries) + 1.4, 3.4), squeeze=False, sharey=True,
                             layout="constrained")
    for ax, s in zip(axes[0], summaries):
        vc = grouped(np.array(s["value_contributions"]["values"]), s["types"])  # (L, 3)
        bottom = np.zeros(len(vc))
        for j, g in enumerate(groups):
            ax.bar(np.arange(1, len(vc) + 1), vc[:, j], bottom=bottom, label=g, color=colours[j])
            bottom += vc[:, j]
        ax.set_title(f"{s['model']} ({s['variant']}/{s['pe']})", fontsize=9)
        ax.set_xlabel("layer", fontsize=9)
        ax.set_xticks(np.arange(1, len(vc) + 1))
        table[s["model"]] = {"variant": s["variant"], "pe": s["pe"], "value_contributions": _rounded(vc),
                             "rollout": _rounded(grouped(np.array(s["rollout"]["values"]), s["types"]))}
    axes[0][0].set_ylabel("value contribution", fontsize=9)
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="outside right upper", fontsize=9, title="token type")
    fig.savefig(out / "compare_value_contributions.png", dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(1.8 * len(summaries) + 3, 3.4), layout="constrained")
    width = 0.8 / len(groups)
    for j, g in enumerate(groups):
        ax.bar(np.arange(len(summaries)) + j * width, [table[s["model"]]["rollout"][j] for s in summaries], width, label=g,
               color=colours[j])
    ax.set_xticks(np.arange(len(summaries)) + width, [f"{s['model']}\n{s['variant']}" for s in summaries], fontsize=8)
    ax.set_ylabel("rollout attribution", fontsize=9)
    ax.set_ylim(0, 1)
    fig.legend(loc="outside right upper", fontsize=9, title="token type")
    fig.savefig(out / "compare_rollout.png", dpi=100)
    plt.close(fig)
    result = {"groups": groups, "models": table, "analyses": [str(Path(d).name) for d in analyses]}
    (out / "compare.json").write_text(json.dumps(result, indent=2))
    return result
