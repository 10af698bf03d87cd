"""The attention analysis: the recorded path is the model's own maths, and rollout is what Abnar &
Zuidema define (checked by hand on a 2-layer toy)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.attention import analysis_forward, by_type, rollout, token_labels, token_types, type_index, value_contributions
from training.config import preset_config
from training.models import DecisionTransformer


def _inputs(cfg, K, seed=0):
    g = torch.Generator().manual_seed(seed)
    rtg = torch.rand(1, K, 1, generator=g) * 20
    obs = torch.randint(0, 256, (1, K, 3, 72, 128), generator=g, dtype=torch.uint8)
    actions = torch.stack([torch.randint(0, n, (1, K), generator=g) for n in (3, 3, 3, 2)], -1)
    return rtg, obs, actions, torch.tensor([[5]])


@pytest.mark.parametrize("variant", ["baseline", "mat", "msat"])
def test_the_analysis_path_gives_the_fast_paths_logits_and_proper_attention(variant):
    cfg = preset_config("tiny", variant=variant).model
    torch.manual_seed(0)
    model = DecisionTransformer(cfg).eval()
    K = cfg.context_len
    rtg, obs, actions, t = _inputs(cfg, K)
    with torch.inference_mode():
        fast = model(rtg, obs, actions, t, inference=True)
    logits, weights, value_norms = analysis_forward(model, rtg, obs, actions, t)
    assert torch.allclose(logits, fast, atol=1e-5), (logits - fast).abs().max()
    T = K * cfg.tokens_per_step - cfg.action_tokens
    assert weights.shape == (cfg.n_layer, 1, cfg.n_head, T, T) and value_norms.shape == (cfg.n_layer, 1, cfg.n_head, T)
    w = weights.numpy()
    assert np.allclose(w.sum(-1), 1.0, atol=1e-5)
    assert np.abs(np.triu(w, k=1)).max() == 0.0  # no weight on a future token
    assert (value_norms.numpy() > 0).all()
    assert all(block.attn.record is None for block in model.blocks)  # the fast path is back
    labels = token_labels(cfg, 5, K)
    assert len(labels) == T and labels[:2] == ["r_5", "s_5"] and labels[-1] == f"s_{5 + K - 1}"
    assert labels[2] == ("a_5" if variant == "baseline" else "a1_5")


def test_rollout_by_hand_on_a_two_layer_toy():
    # two layers, two heads, three tokens; causal rows summing to one
    a1 = np.array([[[1, 0, 0], [0.5, 0.5, 0], [0.2, 0.3, 0.5]],
                   [[1, 0, 0], [0.1, 0.9, 0], [0.6, 0.2, 0.2]]])
    a2 = np.array([[[1, 0, 0], [0.8, 0.2, 0], [0.0, 0.5, 0.5]],
                   [[1, 0, 0], [0.4, 0.6, 0], [0.2, 0.2, 0.6]]])
    weights = np.stack([a1, a2])  # (L, H, T, T)
    # by hand, discard 0: head means, + identity, rows renormalised, second layer times first
    m1 = np.array([[2, 0, 0], [0.3, 1.7, 0], [0.4, 0.25, 1.35]])
    m1 = m1 / m1.sum(1, keepdims=True)  # rows: [1,0,0], [.15,.85,0], [.2,.125,.675]
    m2 = np.array([[2, 0, 0], [0.6, 1.4, 0], [0.1, 0.35, 1.55]])
    m2 = m2 / m2.sum(1, keepdims=True)  # rows: [1,0,0], [.3,.7,0], [.05,.175,.775]
    expected = m2 @ m1
    assert np.allclose(expected[2], [0.05 + 0.175 * 0.15 + 0.775 * 0.2, 0.175 * 0.85 + 0.775 * 0.125, 0.775 * 0.675])
    got = rollout(weights, discard_ratio=0.0)
    assert np.allclose(got, expected)
    # discard half of the 6 causal weights of each fused layer, then + identity:
    # layer 1 fused [[1,0,0],[.3,.7,0],[.4,.25,.35]]: the 3 smallest (.25, .3, .35) go
    kept1 = np.array([[1, 0, 0], [0, 0.7, 0], [0.4, 0, 0]]) + np.eye(3)
    # layer 2 fused [[1,0,0],[.6,.4,0],[.1,.35,.55]]: the 3 smallest (.1, .35, .4) go
    kept2 = np.array([[1, 0, 0], [0.6, 0, 0], [0, 0, 0.55]]) + np.eye(3)
    expected = (kept2 / kept2.sum(1, keepdims=True)) @ (kept1 / kept1.sum(1, keepdims=True))
    got = rollout(weights, discard_ratio=0.5)
    assert np.allclose(got, expected)
    assert np.allclose(got.sum(1), 1.0) and np.abs(np.triu(got, 1)).max() == 0.0


def test_rollout_and_contributions_of_a_real_model_are_distributions_over_the_past():
    cfg = preset_config("tiny", variant="msat").model
    torch.manual_seed(1)
    model = DecisionTransformer(cfg).eval()
    rtg, obs, actions, t = _inputs(cfg, cfg.context_len, seed=3)
    _, weights, value_norms = analysis_forward(model, rtg, obs, actions, t)
    w, v = weights[:, 0].numpy(), value_norms[:, 0].numpy()
    r = rollout(w)
    assert np.allclose(r.sum(1), 1.0) and np.abs(np.triu(r, 1)).max() < 1e-12
    T = w.shape[-1]
    types = type_index(cfg, T)
    n_types = len(token_types(cfg))
    assert n_types == 6 and list(types[:7]) == [0, 1, 2, 3, 4, 5, 0]
    vc = value_contributions(w, v, T - 1, types, n_types)
    assert vc.shape == (cfg.n_layer, n_types) and np.allclose(vc.sum(1), 1.0)
    assert np.isclose(by_type(r[T - 1], types, n_types).sum(), 1.0)
    # a key with no value norm contributes nothing, whatever its attention weight
    v0 = v.copy()
    v0[:, :, types != 1] = 0.0
    assert np.allclose(value_contributions(w, v0, T - 1, types, n_types)[:, 1], 1.0)
