"""Variant grouped: one token per group of sub-actions, one head per group over its joint values;
the joint choice decodes back to sub-actions; with four groups of one it is MAT's layout and
M-SAT's maths; a tiny model learns the expert beyond the majority class."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch

from conftest import run_cli
from datasets import ContextWindowSampler, TrajectoryDataset
from datasets.schema import ACTION_NVEC
from training.attention import token_labels, token_types
from training.config import VARIANTS, ModelConfig, preset_config
from training.dt_player import DecisionTransformerPolicy, act_on_context, choose_actions
from training.models import DecisionTransformer
from training.models.heads import ActionHeads
from training.train import action_accuracy, load_model, train

ALL_ACTIONS = torch.tensor(list(itertools.product(*(range(n) for n in ACTION_NVEC))))  # (54, 4)
GROUPINGS = {1: "turn+move+strafe+attack", 2: "turn+attack,move+strafe", 4: "turn,move,strafe,attack"}


def _batch(B=3, K=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    rtg = torch.randn(B, K, 1, generator=g)
    obs = torch.randint(0, 256, (B, K, 3, 72, 128), generator=g, dtype=torch.uint8)
    actions = torch.stack([torch.randint(0, n, (B, K), generator=g) for n in ACTION_NVEC], -1)
    return rtg, obs, actions, torch.randint(0, 400, (B, 1), generator=g)


def _model(variant, pe="standard", groups=None, K=6):
    torch.manual_seed(0)
    cfg = ModelConfig(variant=variant, pe=pe, groups=groups, n_layer=2, n_head=2, d_model=32, context_len=K,
                      embd_pdrop=0.0, resid_pdrop=0.0, attn_pdrop=0.0)
    return DecisionTransformer(cfg).eval()


def test_grouped_is_a_registered_variant():
    assert "grouped" in VARIANTS


@pytest.mark.parametrize("n_groups,sizes", [(1, (54,)), (2, (6, 9)), (4, (3, 3, 3, 2))])
@pytest.mark.parametrize("pe", ["standard", "none", "action-fourier"])
def test_shapes_and_tokens_per_step(n_groups, sizes, pe):
    if pe == "action-fourier" and n_groups == 1:
        with pytest.raises(ValueError, match="action-fourier' needs several action tokens per step"):
            ModelConfig(variant="grouped", pe=pe, groups=GROUPINGS[1])
        return
    model = _model("grouped", pe, GROUPINGS[n_groups])
    cfg = model.cfg
    assert cfg.action_tokens == n_groups and cfg.tokens_per_step == n_groups + 2
    assert model.heads.sizes == sizes and model.head.out_features == sum(sizes)
    rtg, obs, actions, t = _batch()
    tokens = model.action_tokenizer(actions, model.encode_states(obs))
    assert tokens.shape == (3, 6, n_groups, 32)
    logits = model(rtg, obs, actions, t)
    assert logits.shape == (3, 6, sum(sizes))
    loss = model.loss(logits, actions)
    loss.backward()
    assert abs(loss.item() - np.log(54)) < 0.5  # the whole action's NLL at initialisation, whatever the grouping
    if pe == "action-fourier":
        assert model.action_pe.shape == (n_groups, 32)
    # causal: the logits at step t never see step t's (or later) actions
    later = actions.clone()
    later[:, 3:] = (later[:, 3:] + 1) % torch.tensor(ACTION_NVEC)
    changed = model(rtg, obs, later, t)
    assert torch.allclose(logits[:, :4], changed[:, :4], atol=1e-6) and (logits[:, 4:] - changed[:, 4:]).abs().max() > 1e-5
    assert torch.allclose(model(rtg, obs, actions, t, inference=True)[:, -1], logits[:, -1], atol=1e-5)


def test_four_groups_of_one_are_mats_layout_and_msats_maths():
    grouped, mat, msat = _model("grouped", groups=GROUPINGS[4]), _model("mat"), _model("msat")
    assert grouped.cfg.tokens_per_step == mat.cfg.tokens_per_step == 6 and grouped.cfg.action_tokens == 4
    assert grouped.heads.sizes == mat.heads.sizes == ACTION_NVEC  # one head per sub-action
    assert grouped.head.weight.shape == mat.head.weight.shape == (11, 32)
    assert grouped.cfg.head_groups == mat.cfg.head_groups == ((0,), (1,), (2,), (3,))
    assert len(token_types(grouped.cfg)) == len(token_types(mat.cfg)) == 6
    # every group token carries the state, as M-SAT's tokens do: M-SAT's weights give M-SAT's logits
    grouped.load_state_dict(msat.state_dict())
    rtg, obs, actions, t = _batch()
    assert torch.allclose(grouped(rtg, obs, actions, t), msat(rtg, obs, actions, t), atol=1e-6)
    assert torch.allclose(grouped.loss(grouped(rtg, obs, actions, t), actions), msat.loss(msat(rtg, obs, actions, t), actions))


@pytest.mark.parametrize("groups", [((0, 1, 2, 3),), ((0, 3), (1, 2)), ((0,), (1,), (2,), (3,)), ((1,), (0, 2, 3)), ((2, 0), (3,), (1,))])
def test_every_joint_action_round_trips(groups):
    heads = ActionHeads(groups)
    joint = heads.targets(ALL_ACTIONS)  # (54, G)
    assert joint.shape == (54, len(groups))
    for j, size in enumerate(heads.sizes):
        assert joint[:, j].min() == 0 and joint[:, j].max() == size - 1
    assert len({tuple(row) for row in joint.tolist()}) == 54  # one joint code per action
    assert torch.equal(heads.decode(joint), ALL_ACTIONS)


@pytest.mark.parametrize("groups", [((0, 1, 2, 3),), ((0, 3), (1, 2)), ((0,), (1,), (2,), (3,)), ((1,), (0, 2, 3)), ((2, 0), (3,), (1,))])
def test_the_argmax_is_each_heads_first_best_class_decoded(groups):
    """heads.argmax takes one argmax over the heads side by side (padded to the widest); here each head
    is read on its own, ties to the first class, and its joint value decoded by hand (mixed radix)."""
    heads = ActionHeads(groups)
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(300, sum(heads.sizes), generator=g).round(decimals=1)  # many ties
    logits[:20] = 0.0  # every class tied: the first of each head
    want = np.zeros((300, 4), np.int64)
    start = 0
    for group, size in zip(groups, heads.sizes):
        joint = logits[:, start:start + size].numpy().argmax(1)  # numpy: the first of equal maxima
        for d in reversed(group):
            want[:, d], joint = joint % ACTION_NVEC[d], joint // ACTION_NVEC[d]
        start += size
    assert np.array_equal(heads.argmax(logits).numpy(), want)
    assert np.array_equal(heads.argmax(logits[:20]).numpy(), np.zeros((20, 4)))
    assert torch.equal(heads.argmax(logits[None])[0], heads.argmax(logits))  # any leading dimensions


def test_choosing_decodes_the_joint_argmax_and_reports_its_marginals():
    heads = ActionHeads(((0, 3), (1, 2)))
    logits = torch.full((2, 15), -10.0)
    target = torch.tensor([[2, 1, 0, 1], [0, 2, 2, 0]])
    codes = heads.targets(target)  # (2, 2)
    for row in range(2):
        logits[row, codes[row, 0]] = 5.0
        logits[row, 6 + codes[row, 1]] = 5.0
    chosen, probs = choose_actions(heads, logits, greedy=True)
    assert torch.equal(chosen, target)
    sampled, _ = choose_actions(heads, logits, greedy=False, generator=torch.Generator().manual_seed(0))
    assert torch.equal(sampled, target)  # the probability mass sits on the target
    assert [p.shape for p in probs] == [(2, 3), (2, 3), (2, 3), (2, 2)]
    joint = torch.softmax(logits[:, :6], -1).reshape(2, 3, 2)  # (turn, attack)
    assert torch.allclose(probs[0], joint.sum(2)) and torch.allclose(probs[3], joint.sum(1))
    assert all(torch.allclose(p.sum(-1), torch.ones(2)) for p in probs)
    # a player's step asks for no probabilities: the same actions, greedy or drawn from the same seed
    logits = torch.randn(64, 15, generator=torch.Generator().manual_seed(1))
    for greedy in (True, False):
        want, _ = choose_actions(heads, logits, greedy, torch.Generator().manual_seed(2))
        got, none = choose_actions(heads, logits, greedy, torch.Generator().manual_seed(2), probabilities=False)
        assert torch.equal(got, want) and none is None
    assert len({tuple(row) for row in want.tolist()}) > 10  # drawn: many different actions


def test_attention_labels_name_the_group_tokens():
    cfg = ModelConfig(variant="grouped", groups="move+strafe,attack+turn")
    assert token_types(cfg) == ["rtg", "state", "a:turn+attack", "a:move+strafe"]
    assert token_labels(cfg, 7, 2) == ["r_7", "s_7", "TA_7", "MS_7", "r_8", "s_8"]


@pytest.mark.parametrize("groups,message", [
    ("turn+jump,move,strafe,attack", "unknown sub-action 'jump'; valid names are turn, move, strafe, attack"),
    ("turn+move,move+strafe,attack", "'move' is in more than one group"),
    ("turn+attack,move", "leave out strafe: the groups must be a partition of turn, move, strafe, attack"),
    ([["turn"], [], ["move", "strafe", "attack"]], "group 2 is empty"),
    (3, "groups must be 'auto', a string like 'turn\\+attack,move\\+strafe' or a list of lists"),
])
def test_bad_groups_are_refused_naming_the_valid_ones(groups, message):
    with pytest.raises(ValueError, match=message):
        ModelConfig(variant="grouped", groups=groups)


def test_groups_are_for_variant_grouped_and_normalised():
    with pytest.raises(ValueError, match="groups apply to variant grouped only; variant 'msat' has fixed action tokens"):
        ModelConfig(variant="msat", groups="turn,move,strafe,attack")
    a = ModelConfig(variant="grouped", groups="move+strafe,attack+turn")
    assert a.groups == (("turn", "attack"), ("move", "strafe"))
    assert a == ModelConfig(variant="grouped", groups=[["turn", "attack"], ["strafe", "move"]])  # as read back from JSON
    assert ModelConfig(variant="grouped").groups == "auto"
    with pytest.raises(ValueError, match="not resolved yet"):
        ModelConfig(variant="grouped").action_tokens
    assert preset_config("tiny", variant="grouped", groups="turn+attack,move+strafe").model.tokens_per_step == 4


def test_tiny_grouped_model_learns_the_expert_and_plays(expert_data, tmp_path):
    """Held-out per-sub-action accuracy beats always predicting the majority class by 8 points (the
    margin M-SAT's own test uses); 'auto' groups are resolved from the data and saved with the model."""
    config = preset_config("tiny", variant="grouped", groups="auto", epochs=1, learning_rate=3e-3)
    with TrajectoryDataset.open(expert_data / "train") as ds:
        metrics = train(config, ds, tmp_path / "run", progress=False)
    model, saved = load_model(tmp_path / "run" / "model.pt")
    assert saved.model.groups != "auto" and [list(g) for g in saved.model.groups] == metrics["groups"]
    assert model.cfg.tokens_per_step == len(saved.model.groups) + 2
    with TrajectoryDataset.open(expert_data / "heldout") as held:
        sampler = ContextWindowSampler(held, config.model.context_len, 32, seed=0, in_memory=True)
        result = action_accuracy(model, sampler, batches=8, device=torch.device("cpu"))
        episode = held.episode(0)
    acc, majority = np.mean(result["accuracy"]), np.mean(result["majority"])
    assert metrics["loss"] < 3.0
    assert acc > majority + 0.08, (result, metrics)
    # playing: the player and /v1/act's stateless path give valid sub-actions and per-sub-action marginals
    policy = DecisionTransformerPolicy(model, 1, 10.0, greedy=True)
    for frame in episode.obs[:5]:
        action = policy.act(frame[None], np.array([0]))[0]
        assert all(0 <= a < n for a, n in zip(action, ACTION_NVEC))
    chosen, probs = act_on_context(model, episode.obs[:4], episode.actions[:3], episode.rewards[:3], target_rtg=10.0)
    assert len(chosen) == 4 and [len(p) for p in probs] == list(ACTION_NVEC)
    assert all(abs(sum(p) - 1.0) < 1e-5 for p in probs)


def test_the_cli_trains_and_evaluates_a_grouped_model(expert_data, tmp_path):
    out = tmp_path / "cli"
    trained = run_cli("train", "--data", expert_data / "heldout", "--out", out, "--preset", "tiny", "--variant", "grouped",
                      "--groups", "move+strafe,attack+turn", "--max-timesteps", 400, "--eval-episodes", 1, "--eval-envs", 1)
    assert "trained grouped/standard (groups turn+attack,move+strafe)" in trained.stdout and "epoch 1: return" in trained.stdout
    result = json.loads(run_cli("eval", "--model", out, "--episodes", 2, "--envs", 2, "--target-rtg", "auto").stdout)
    assert result["episodes"] == 2
    refused = run_cli("train", "--data", expert_data / "heldout", "--out", tmp_path / "bad", "--preset", "tiny",
                      "--variant", "grouped", "--groups", "turn+attack", check=False)
    assert refused.returncode == 2 and "leave out move, strafe" in refused.stderr
