"""One-hot layouts of the (turn, move, strafe, attack) action in the 11-wide space of thesis Table 6.2."""

from __future__ import annotations

import itertools

import torch

from datasets.schema import ACTION_NVEC

OFFSETS = (0, *itertools.accumulate(ACTION_NVEC[:-1]))  # (0, 3, 6, 9): where each sub-action's segment starts
WIDTH = sum(ACTION_NVEC)  # 11


def per_subaction_one_hot(actions: torch.Tensor) -> torch.Tensor:
    """(B, K, 4) int64 -> (B, K, 4, 11): row j is sub-action j one-hot within its own segment."""
    index = actions + torch.tensor(OFFSETS, device=actions.device)  # (B, K, 4)
    return torch.nn.functional.one_hot(index, WIDTH).float()


def multi_hot(actions: torch.Tensor) -> torch.Tensor:
    """(B, K, 4) int64 -> (B, K, 11): the whole action, Table 6.2's encoding."""
    return per_subaction_one_hot(actions).sum(dim=2)
