"""The Decision Transformer variants: shapes, causality, position encodings, refusal of bad names."""

from __future__ import annotations

import pytest
import torch

from training.config import ModelConfig, preset_config
from training.models import DecisionTransformer

COMBOS = [("baseline", "standard"), ("baseline", "none"), ("mat", "standard"), ("mat", "none"),
          ("mat", "action-fourier"), ("msat", "standard"), ("msat", "none")]


def _batch(B=3, K=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    rtg = torch.randn(B, K, 1, generator=g)
    obs = torch.randint(0, 256, (B, K, 3, 72, 128), generator=g, dtype=torch.uint8)
    actions = torch.stack([torch.randint(0, n, (B, K), generator=g) for n in (3, 3, 3, 2)], -1)
    timesteps = torch.randint(0, 400, (B, 1), generator=g)
    return rtg, obs, actions, timesteps


def _model(variant, pe, K=6):
    torch.manual_seed(0)
    groups = (("turn", "attack"), ("move", "strafe")) if variant == "grouped" else None
    cfg = ModelConfig(variant=variant, pe=pe, n_layer=2, n_head=2, d_model=32, context_len=K,
                      embd_pdrop=0.0, resid_pdrop=0.0, attn_pdrop=0.0, groups=groups)
    return DecisionTransformer(cfg).eval()


@pytest.mark.parametrize("variant,pe", COMBOS)
def test_shapes_loss_and_token_counts(variant, pe):
    model = _model(variant, pe)
    rtg, obs, actions, t = _batch()
    logits = model(rtg, obs, actions, t)
    assert logits.shape == (3, 6, 11)
    loss = model.loss(logits, actions)
    loss.backward()
    assert torch.isfinite(loss) and 3.0 < loss.item() < 5.0  # ~ ln3*3 + ln2 at initialisation
    assert model.cfg.tokens_per_step == (3 if variant == "baseline" else 6)
    assert hasattr(model, "pos_emb") == (pe != "none")


@pytest.mark.parametrize("variant,pe", COMBOS)
def test_actions_are_predicted_before_they_are_seen(variant, pe):
    """Logits at step t depend on states up to t and actions before t, never on action t or later."""
    model = _model(variant, pe)
    rtg, obs, actions, t = _batch()
    base = model(rtg, obs, actions, t)
    later = actions.clone()
    later[:, 3:] = (later[:, 3:] + 1) % torch.tensor([3, 3, 3, 2])
    changed = model(rtg, obs, later, t)
    assert torch.allclose(base[:, :4], changed[:, :4], atol=1e-7)
    assert (base[:, 4:] - changed[:, 4:]).abs().max() > 1e-5
    obs2 = obs.clone()
    obs2[:, 3] = 255 - obs2[:, 3]
    assert not torch.allclose(base[:, 3], model(rtg, obs2, actions, t)[:, 3], atol=1e-4)
    # inference: the last step holds rtg and state only, and gives the same last logits
    assert torch.allclose(model(rtg, obs, actions, t, inference=True)[:, -1], base[:, -1], atol=1e-5)


def test_position_encoding_matters_only_when_on():
    rtg, obs, actions, t = _batch()
    for pe, should_change in (("standard", True), ("none", False)):
        model = _model("mat", pe)
        a, b = model(rtg, obs, actions, t), model(rtg, obs, actions, t + 50)
        assert (not torch.allclose(a, b, atol=1e-5)) == should_change, pe
    fourier = _model("mat", "action-fourier")
    assert fourier.action_pe.shape == (4, 32) and not torch.allclose(fourier.action_pe[0], fourier.action_pe[1])


def test_padding_mask_hides_padded_steps():
    model = _model("msat", "standard")
    rtg, obs, actions, t = _batch()
    mask = torch.ones(3, 6, dtype=torch.bool)
    mask[:, :2] = False
    a = model(rtg, obs, actions, t, mask)
    obs2 = obs.clone()
    obs2[:, :2] = 0
    b = model(rtg, obs2, actions, t, mask)
    assert torch.allclose(a[:, 2:], b[:, 2:], atol=1e-5)


@pytest.mark.parametrize("variant,pe", COMBOS + [("grouped", "standard")])
@pytest.mark.parametrize("padded", [False, True])
def test_the_last_step_alone_gives_the_full_passs_last_logits(variant, pe, padded):
    """Serving computes the last block for the last token only (last_step_only); the logits must be
    the full inference pass's last step's, with and without left padding, and changing any earlier
    step's frame must still change them (the last token still attends to every step)."""
    model = _model(variant, pe)
    rtg, obs, actions, t = _batch()
    mask = None
    if padded:
        mask = torch.ones(3, 6, dtype=torch.bool)
        mask[:, :2] = False
    with torch.inference_mode():
        full = model(rtg, obs, actions, t, mask, inference=True)
        last = model(rtg, obs, actions, t, mask, inference=True, last_step_only=True)
        assert last.shape == (3, 1, full.shape[-1])
        torch.testing.assert_close(last, full[:, -1:], rtol=1e-5, atol=1e-6)
        obs2 = obs.clone()
        obs2[:, 3] = 255 - obs2[:, 3]
        moved = model(rtg, obs2, actions, t, mask, inference=True, last_step_only=True)
        assert (moved - last).abs().max() > 1e-4
    with pytest.raises(AssertionError, match="inference=True"):
        model(rtg, obs, actions, t, last_step_only=True)


@pytest.mark.parametrize("variant,pe", [("baseline", "standard"), ("msat", "none"), ("mat", "action-fourier"), ("grouped", "standard")])
def test_the_serving_copy_computes_what_bf16_autocast_computes_bit_for_bit(variant, pe):
    """The server's bf16 copy (training.dt_player.serving_model: bf16 weights, inputs cast per Linear,
    conv1's 1/255 folded in once, oneDNN-packed weights where torch has them) runs without autocast;
    its state embeddings and logits must equal the model's under bf16 autocast with its weights cast
    to bf16 exactly, at every context length and batch size, and differ from the fp32 pass only by
    bf16 rounding (a broken copy -- a weight left out, the 1/255 applied twice -- misses both)."""
    import copy

    from training.dt_player import serving_model

    model = _model(variant, pe)
    cast = copy.deepcopy(model)
    for module in cast.modules():
        if isinstance(module, (torch.nn.Linear, torch.nn.Conv2d)):
            module.to(torch.bfloat16)
    twin, fp32_twin = serving_model(model, True), serving_model(model, False)
    assert serving_model(model, True) is twin and serving_model(model, False) is fp32_twin and fp32_twin is not model
    for B, K in [(1, 6), (3, 2), (5, 1)]:
        rtg, obs, actions, t = _batch(B, K, seed=B)
        with torch.inference_mode():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                want_states = cast.encode_states(obs)
                want = cast(rtg, None, actions, t, inference=True, states=want_states, last_step_only=True)
            states = twin.encode_states(obs)
            got = twin(rtg, None, actions, t, inference=True, states=states, last_step_only=True)
            fp32 = model(rtg, obs, actions, t, inference=True, last_step_only=True)
            assert torch.equal(fp32_twin(rtg, obs, actions, t, inference=True, last_step_only=True), fp32)  # fp32: exactly the model
        assert states.dtype == got.dtype == torch.bfloat16
        assert torch.equal(states, want_states) and torch.equal(got, want)
        torch.testing.assert_close(got.float(), fp32, rtol=0.05, atol=0.05)
    assert model.frozen_first_conv is None  # the model itself is untouched: it may still train


@pytest.mark.parametrize("variant,pe", [("baseline", "standard"), ("msat", "none"), ("mat", "action-fourier"), ("grouped", "standard")])
@pytest.mark.parametrize("bf16", [True, False])
def test_the_serving_copy_runs_traced_graphs_that_give_the_eager_answers(variant, pe, bf16):
    """training.dt_player traces the serving copy's one-frame CNN pass and its transformer pass at the
    full context once (the graphs run without the GIL), and checks each against the eager pass at
    each new batch size, on that call's input only; here they must give the eager answers on other
    inputs of those sizes too. Shorter contexts, several frames a row, and a model that is not a
    frozen serving copy run eagerly."""
    from training.dt_player import _TRACED, _encode, _last_step, _packed_weights, encode_frames, last_step_logits, serving_model

    model = _model(variant, pe)  # context_len 6
    twin = serving_model(model, bf16)
    for B, seed in [(1, 11), (3, 12), (1, 13), (3, 14)]:
        rtg, obs, actions, t = _batch(B, 6, seed=seed)
        with torch.inference_mode():
            states = twin.encode_states(obs)
            want = twin(rtg, None, actions, t, inference=True, states=states, last_step_only=True)
            got = last_step_logits(twin, rtg, actions, t, states)
            frame = obs[:, -1:]
            assert torch.equal(encode_frames(twin, frame), twin.encode_states(frame))
        assert got.shape == (B, 1, sum(model.heads.sizes)) and torch.equal(got, want)
    traces = _TRACED[twin]
    assert sorted(traces, key=lambda c: c.__name__) == [_encode, _last_step]
    for trace in traces.values():
        assert isinstance(trace.graph, torch.jit.ScriptModule) and trace.exact == {1: True, 3: True}
    if _packed_weights(twin):  # bf16 where torch has oneDNN's packed linear: the graphs run it too, on their weight inputs
        assert all("mkldnn::_linear_pointwise" in str(trace.graph.inlined_graph) for trace in traces.values())
    rtg, obs, actions, t = _batch(2, 4, seed=15)
    with torch.inference_mode():
        states = twin.encode_states(obs)
        assert torch.equal(last_step_logits(twin, rtg, actions, t, states),
                           twin(rtg, None, actions, t, inference=True, states=states, last_step_only=True))
        assert torch.equal(encode_frames(twin, obs), states)
        rtg, obs, actions, t = _batch(2, 6, seed=16)
        fp32_states = model.encode_states(obs)
        assert torch.equal(last_step_logits(model, rtg, actions, t, fp32_states),
                           model(rtg, None, actions, t, inference=True, states=fp32_states, last_step_only=True))
        assert torch.equal(encode_frames(model, obs[:, -1:]), model.encode_states(obs[:, -1:]))
    assert all(trace.exact == {1: True, 3: True} for trace in traces.values()) and model not in _TRACED


def test_weight_decay_only_on_matrices():
    model = _model("msat", "standard")
    decay, no_decay = model.param_groups(0.1)
    assert all(p.dim() >= 2 for p in decay["params"])
    assert any(p is model.pos_emb for p in no_decay["params"])
    assert any(p is model.global_pos_emb.weight for p in no_decay["params"])
    assert len(decay["params"]) + len(no_decay["params"]) == len(list(model.parameters()))


def test_unknown_names_are_refused_with_the_choices():
    with pytest.raises(ValueError, match="unknown variant 'gato'; choose one of baseline, mat, msat"):
        ModelConfig(variant="gato")
    with pytest.raises(ValueError, match="unknown position encoding 'rope'; choose one of standard, none, action-fourier"):
        ModelConfig(pe="rope")
    with pytest.raises(ValueError, match="needs several action tokens"):
        ModelConfig(variant="baseline", pe="action-fourier")
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        preset_config("huge")
    with pytest.raises(ValueError, match="unknown setting 'layers'"):
        preset_config("tiny", layers=3)
    for seed in (-1, 2**31):  # numpy refuses a negative seed, torch one past 64 bits: each late, in its own words
        with pytest.raises(ValueError, match=rf"seed must be in \[0, 2147483647\], got {seed}"):
            preset_config("tiny", seed=seed)
    thesis = preset_config("thesis", variant="msat")
    assert (thesis.model.n_layer, thesis.model.n_head, thesis.model.d_model, thesis.model.context_len) == (8, 8, 128, 60)
    assert (thesis.batch_size, thesis.learning_rate, thesis.warmup, thesis.epochs, thesis.max_timesteps) == (128, 5e-3, 2000, 5, 500_000)
    assert (thesis.model.embd_pdrop, thesis.model.resid_pdrop, thesis.model.attn_pdrop) == (0.1, 0.1, 0.3)


@pytest.mark.parametrize("variant", ["baseline", "msat"])
def test_policy_with_cached_state_embeddings_equals_the_full_forward(variant):
    """The playing policy keeps state embeddings, not frames; its logits must be those of a
    forward pass over the raw frames of the same context (also once the context has rolled, and
    past the end of its window's buffer of 2K rows, twice); the server's one-environment players,
    stepped together (``act_together``), must choose the same actions."""
    import numpy as np

    from training.dt_player import DecisionTransformerPolicy, act_together

    K = 4
    model = _model(variant, "standard", K=K)
    policy = DecisionTransformerPolicy(model, num_envs=2, target_return=5.0, greedy=True)
    # the server's way: one-environment players stepped together (fp32 serving copy, traced at the full context)
    players = [DecisionTransformerPolicy(model, num_envs=1, target_return=5.0, greedy=True) for _ in range(2)]
    g = np.random.default_rng(0)
    frames, rewards, actions = [], [], []
    for t in range(3 * K + 2):
        obs = g.integers(0, 256, (2, 3, 72, 128), dtype=np.uint8)
        chosen = policy.act(obs, np.array([0, 1]))
        np.testing.assert_array_equal(act_together(players, obs), chosen)
        frames.append(obs)
        actions.append(chosen)
        # the same context, computed from raw frames
        lo = max(0, t + 1 - K)
        o = torch.from_numpy(np.stack(frames[lo:], 1))  # (2, L, 3, 72, 128)
        a = torch.from_numpy(np.stack(actions[lo:], 1))
        rtg = 5.0 - np.concatenate([np.zeros((2, 1)), np.cumsum(np.stack(rewards, 1), 1)], 1) if rewards else np.full((2, 1), 5.0)
        rtg = torch.tensor(rtg[:, lo:], dtype=torch.float32)[..., None]
        with torch.inference_mode():
            logits = model(rtg, o, a, torch.full((2, 1), lo), inference=True)[:, -1]
        expected = np.stack([p.argmax(-1).numpy() for p in torch.split(logits, (3, 3, 3, 2), -1)], -1)
        np.testing.assert_array_equal(chosen, expected)
        r = g.normal(size=2)
        rewards.append(r)
        policy.observe(0, r[0])
        policy.observe(1, r[1])
        players[0].observe(0, r[0])
        players[1].observe(0, r[1])


def test_a_model_trained_on_episode_windows_is_played_on_episode_windows():
    """A model trained with sampler mode "episode" saw windows left-padded to K, masked, with every
    step's timestep; each player (evaluation's, the sessions' ``act_together`` and the stateless
    ``act_on_context``) must choose what that window's forward pass gives, from the first step on,
    and that window is not the dt-atari one (unpadded, the first timestep): the logits differ."""
    import numpy as np

    from training.dt_player import DecisionTransformerPolicy, act_on_context, act_together

    K = 4
    model = _model("msat", "standard", K=K)
    model.windows = "episode"
    policy = DecisionTransformerPolicy(model, num_envs=1, target_return=5.0, greedy=True)
    player = DecisionTransformerPolicy(model, num_envs=1, target_return=5.0, greedy=True)
    g = np.random.default_rng(1)
    frames, rewards, actions, differs = [], [], [], []
    for t in range(K + 3):
        obs = g.integers(0, 256, (1, 3, 72, 128), dtype=np.uint8)
        chosen = policy.act(obs, np.array([0]))
        np.testing.assert_array_equal(act_together([player], obs), chosen)
        frames.append(obs[0])
        lo = max(0, t + 1 - K)
        rtg = 5.0 - np.concatenate([[0.0], np.cumsum(rewards)])[lo:]
        stateless, _ = act_on_context(model, np.stack(frames[lo:]), np.array(actions[lo:], np.int64).reshape(-1, 4),
                                      np.array(rewards[lo:]), target_rtg=float(rtg[0]), timestep=lo)
        np.testing.assert_array_equal(stateless, chosen[0])
        pad, n = K - (t + 1 - lo), t + 1 - lo
        o = torch.zeros(1, K, 3, 72, 128, dtype=torch.uint8)
        o[0, pad:] = torch.from_numpy(np.stack(frames[lo:]))
        a = torch.zeros(1, K, 4, dtype=torch.int64)
        a[0, pad:pad + n - 1] = torch.tensor(np.array(actions[lo:], np.int64).reshape(-1, 4))
        r = torch.zeros(1, K, 1)
        r[0, pad:, 0] = torch.tensor(rtg, dtype=torch.float32)
        ts = torch.zeros(1, K, dtype=torch.int64)
        ts[0, pad:] = torch.arange(lo, t + 1)
        with torch.inference_mode():
            logits = model(r, o, a, ts, torch.arange(K)[None] >= pad, inference=True)[:, -1]
            atari = model(r[:, pad:], o[:, pad:], a[:, pad:], ts[:, pad:pad + 1], inference=True)[:, -1]
        differs.append(float((logits - atari).abs().max()))
        expected = np.stack([p.argmax(-1).numpy() for p in torch.split(logits, (3, 3, 3, 2), -1)], -1)
        np.testing.assert_array_equal(chosen, expected)
        actions.append(chosen[0])
        rewards.append(float(g.normal()))
        policy.observe(0, rewards[-1])
        player.observe(0, rewards[-1])
    assert min(differs[1:]) > 1e-3, differs  # from the second step on (at the first, both see timestep 0)
