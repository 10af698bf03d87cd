"""The plain-torch policy computes exactly what Sample Factory's own actor-critic computes."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from conftest import sample_factory_actor_critic
from workers.appo_policy import ActionMixing, AppoPolicyNet, BatchedAppoPolicy, convert_sample_factory_state


def test_logits_equal_sample_factory_actor_critic():
    cfg, sf_model = sample_factory_actor_critic()
    net = AppoPolicyNet(rnn_size=cfg.rnn_size)
    net.load_state_dict(convert_sample_factory_state(sf_model.state_dict()))
    net.eval()
    rng = np.random.default_rng(1)
    B = 5
    h_sf = torch.from_numpy(rng.normal(size=(B, cfg.rnn_size)).astype(np.float32))
    h_ours = h_sf.clone()
    with torch.no_grad():
        for _ in range(3):  # three recurrent steps
            obs = torch.from_numpy(rng.integers(0, 256, size=(B, 3, 72, 128), dtype=np.uint8))
            out = sf_model(sf_model.normalize_obs({"obs": obs}), h_sf)
            logits, value, h_ours = net(obs, h_ours)
            h_sf = out["new_rnn_states"]
            assert torch.allclose(logits, out["action_logits"], atol=1e-5), (logits - out["action_logits"]).abs().max()
            assert torch.allclose(value, out["values"], atol=1e-5)
            assert torch.allclose(h_ours, h_sf, atol=1e-5)
    assert logits.shape == (B, 11) and logits.std() > 0


def test_batched_policy_actions_and_mixing():
    torch.manual_seed(0)
    net = AppoPolicyNet().eval()
    obs = np.random.default_rng(0).integers(0, 256, size=(4, 3, 72, 128), dtype=np.uint8)
    greedy = BatchedAppoPolicy(net, 4, ActionMixing(greedy=True))
    a1 = greedy.act(obs, np.arange(4))
    greedy.reset(0), greedy.reset(1), greedy.reset(2), greedy.reset(3)
    assert np.array_equal(a1, greedy.act(obs, np.arange(4))), "greedy from the same state is deterministic"
    assert a1.shape == (4, 4) and (a1 < np.array([3, 3, 3, 2])).all()
    assert not greedy.hidden.eq(0).all(), "the GRU state advances"
    sampled = [BatchedAppoPolicy(net, 4, ActionMixing(), seed=s).act(obs, np.arange(4)) for s in (1, 1, 2)]
    assert np.array_equal(sampled[0], sampled[1])
    noisy = BatchedAppoPolicy(net, 4, ActionMixing(greedy=True, epsilon=1.0), seed=3)
    draws = np.concatenate([noisy.act(obs, np.arange(4)) for _ in range(50)])
    assert len(np.unique(draws[:, 0])) == 3 and len(np.unique(draws[:, 3])) == 2
    with pytest.raises(ValueError, match="epsilon must be in"):
        ActionMixing(epsilon=1.5)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        ActionMixing(temperature=0)


def test_export_writes_weights_card_and_checksum(policy_registry):
    import json

    from datasets.writer import sha256_of
    from workers.policy_registry import PolicyRegistry

    reg = PolicyRegistry(policy_registry)
    assert reg.names() == ["tiny-expert"]
    card = reg.card("tiny-expert")
    policy = policy_registry / "tiny-expert" / "policy.pt"
    assert card["sha256"] == sha256_of(policy) and card["frames_trained"] == 1234 and card["train_step"] == 7
    ev = card["evaluation"]
    assert ev["episodes"] == 3 == len(ev["returns"]) == len(ev["seeds"]) and len(set(ev["seeds"])) == 3
    assert ev["return_mean"] == pytest.approx(np.mean(ev["returns"]))
    assert "corridor appo export" in card["command"]
    blob = torch.load(policy, weights_only=True)  # no optimizer, nothing but tensors and plain values
    assert set(blob) == {"state_dict", "meta"} and "optimizer" not in json.dumps(blob["meta"])
    assert policy.stat().st_size < 12.5e6
    assert "return" in (policy_registry / "tiny-expert" / "card.md").read_text()
    with pytest.raises(KeyError, match="unknown policy 'nope'.*tiny-expert"):
        reg.card("nope")
    with pytest.raises(ValueError, match="invalid policy name"):
        reg.card("../tiny-expert")
