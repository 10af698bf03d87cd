"""Looking inside a Decision Transformer: attention weights, value contributions and attention rollout.

The analysis forward pass (:func:`analysis_forward`) runs the model with every attention layer
recording its per-head weights and value norms (the training path keeps
``scaled_dot_product_attention``; this one writes attention out and gives the same logits). On
top of it, for one query token (the last state token of a context, where the action is read):

* **value contributions** (Kobayashi et al. 2020, "Attention is not only a weight"): key ``j``
  contributes ``alpha_ij * ||v_j W_O^h||`` to query ``i`` in head ``h``; averaged over heads and
  summed per token type (return-to-go, state, each action-token position), as fractions;
* **attention rollout** (Abnar & Zuidema 2020): heads fused by their mean, the smallest
  ``discard_ratio`` of each layer's causal weights set to zero (0.9 in the thesis), the identity
  added for the residual stream, rows renormalised, and the layers multiplied, first layer last;
* per-layer, per-head heatmaps with token labels ``r_t``, ``s_t``, ``a_t`` (baseline) or
  ``a1_t..a4_t`` (MAT, M-SAT).
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from training.config import ModelConfig
from training.models import DecisionTransformer

DISCARD_RATIO = 0.9  # the thesis's attention-rollout setting


def token_types(cfg: ModelConfig) -> list[str]:
    """The kinds of token of one step, in order: rtg, state, then a (baseline) or a1..a4."""
    acts = ["a"] if cfg.action_tokens == 1 else [f"a{i + 1}" for i in range(cfg.action_tokens)]
    return ["rtg", "state", *acts]


def token_labels(cfg: ModelConfig, first_timestep: int, steps: int, inference: bool = True) -> list[str]:
    """``r_t, s_t, a_t`` / ``a1_t..a4_t`` for ``steps`` steps from ``first_timestep`` (the last step
    without its action tokens when ``inference``)."""
    kinds = ["r", "s"] + (["a"] if cfg.action_tokens == 1 else [f"a{i + 1}" for i in range(cfg.action_tokens)])
    labels = [f"{k}_{first_timestep + s}" for s in range(steps) for k in kinds]
    return labels[: len(labels) - cfg.action_tokens] if inference else labels


def type_index(cfg: ModelConfig, n_tokens: int) -> np.ndarray:
    """(T,) the index into :func:`token_types` of each token position."""
    return np.arange(n_tokens) % cfg.tokens_per_step


@contextlib.contextmanager
def recording(model: DecisionTransformer):
    """Every attention layer appends {weights, value_norms} of each forward to the yielded list."""
    layers: list[list] = [[] for _ in model.blocks]
    for block, store in zip(model.blocks, layers):
        block.attn.record = store
    try:
        yield layers
    finally:
        for block in model.blocks:
            block.attn.record = None


@torch.inference_mode()
def analysis_forward(model: DecisionTransformer, returns_to_go, obs, actions, timesteps, *, states=None, inference: bool = True):
    """(logits, weights (L, B, H, T, T), value_norms (L, B, H, T)) of one forward pass in eval mode."""
    was_training = model.training
    model.eval()
    try:
        with recording(model) as layers:
            logits = model(returns_to_go, obs, actions, timesteps, inference=inference, states=states)
    finally:
        model.train(was_training)
    weights = torch.stack([layer[-1]["weights"] for layer in layers])
    value_norms = torch.stack([layer[-1]["value_norms"] for layer in layers])
    return logits, weights, value_norms


def value_contributions(weights: np.ndarray, value_norms: np.ndarray, query: int, types: np.ndarray, n_types: int) -> np.ndarray:
    """(L, n_types) fraction of each token type in what ``query`` takes from its keys, per layer.

    ``weights`` (L, H, T, T) and ``value_norms`` (L, H, T) of one sample."""
    contrib = (weights[:, :, query, :] * value_norms).mean(axis=1)  # (L, T): head mean of alpha_qj ||v_j W_O^h||
    by_type = np.stack([contrib[:, types == k].sum(axis=1) for k in range(n_types)], axis=1)  # (L, n_types)
    return by_type / np.maximum(by_type.sum(axis=1, keepdims=True), 1e-12)


def rollout(weights: np.ndarray, discard_ratio: float = DISCARD_RATIO) -> np.ndarray:
    """(T, T) attention rollout of one sample's ``weights`` (L, H, T, T); row ``i`` sums to 1 and
    has no weight on tokens after ``i``."""
    L, _, T, _ = weights.shape
    causal = np.tril(np.ones((T, T), dtype=bool))
    result = np.eye(T)
    for layer in range(L):
        a = weights[layer].mean(axis=0).astype(np.float64)  # heads fused by the mean
        if discard_ratio > 0:
            allowed = a[causal]
            k = int(np.floor(discard_ratio * allowed.size))
            if k > 0:
                threshold = np.partition(allowed, k - 1)[k - 1]
                a = np.where(causal & (a > threshold), a, 0.0)  # the smallest fraction set to zero
        a = a + np.eye(T)  # the residual stream
        a = a / a.sum(axis=1, keepdims=True)
        result = a @ result
    return result


def by_type(row: np.ndarray, types: np.ndarray, n_types: int) -> np.ndarray:
    """(n_types,) a row of attributions summed per token type."""
    return np.array([row[types == k].sum() for k in range(n_types)])
