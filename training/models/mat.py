"""MAT action tokeniser: one token per sub-action, no state.

Each of the 4 sub-actions is one-hot encoded in its own segment of the 11-wide vector (so the
shared MLP can tell 'turn left' from 'move forward'), then passed through one shared 2-layer MLP.
"""

from __future__ import annotations

import torch
from torch import nn

from training.models.onehot import per_subaction_one_hot


class MatActionTokenizer(nn.Module):
    n_tokens = 4

    def __init__(self, d_model: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(11, d_model), nn.GELU(), nn.Linear(d_model, d_model))

    def forward(self, actions: torch.Tensor, state_tokens: torch.Tensor) -> torch.Tensor:
        """actions (B, K, 4) int64 -> action tokens (B, K, 4, C)."""
        return self.mlp(per_subaction_one_hot(actions))  # (B, K, 4, 11) -> (B, K, 4, C)
