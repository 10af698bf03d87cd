"""The committed APPO expert itself: its card matches its weights, and it plays far above random."""

from __future__ import annotations

import numpy as np

from workers.appo_policy import BatchedAppoPolicy
from workers.evaluation import evaluate
from datasets.writer import sha256_of
from workers.policy_registry import PolicyRegistry

EXPERT = "deadly-corridor-appo"


def test_the_committed_expert_is_what_its_card_says():
    reg = PolicyRegistry()
    card = reg.card(EXPERT)
    assert sha256_of(reg.root / EXPERT / "policy.pt") == card["sha256"]
    net, _ = reg.load_net(EXPERT)  # checks the SHA-256 itself too
    result = evaluate(BatchedAppoPolicy(net, 5, seed=0, policy_id=EXPERT), episodes=10, seed=0, num_envs=5)
    # random play scores -0.47 on these episodes; this expert 18.95 over 100 (its card). A floor of 12 over 10
    # episodes fails for a broken network, a wrong observation pipeline or the wrong weights.
    assert result.mean > 12.0, result.returns
    assert np.mean([o == "vest" for o in result.outcomes]) >= 0.5


def test_the_committed_expert_card_names_no_path_of_the_machine_that_made_it():
    reg = PolicyRegistry()
    card = reg.card(EXPERT)
    text = (reg.root / EXPERT / "card.json").read_text() + (reg.root / EXPERT / "card.md").read_text()
    for word in text.replace("=", " ").replace("`", " ").replace('"', " ").split():
        assert not word.startswith("/"), word  # $TRAIN_DIR stands for Sample Factory's train_dir
    assert card["command"].startswith(f"corridor appo export $TRAIN_DIR/deadly_corridor_appo/checkpoint_p0/{card['source_checkpoint']}")
    assert "--train_dir=$TRAIN_DIR" in card["training"]["sample_factory_command_line"]
