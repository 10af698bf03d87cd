"""Baseline action tokeniser: the whole multi-discrete action as one token.

The action is one-hot encoded into the 11-wide vector of thesis Table 6.2
([N L R | N F B | N SL SR | N A]) and passed through a 2-layer MLP.
"""

from __future__ import annotations

import torch
from torch import nn

from training.models.onehot import multi_hot


class BaselineActionTokenizer(nn.Module):
    n_tokens = 1

    def __init__(self, d_model: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(11, d_model), nn.GELU(), nn.Linear(d_model, d_model))

    def forward(self, actions: torch.Tensor, state_tokens: torch.Tensor) -> torch.Tensor:
        """actions (B, K, 4) int64, state tokens (B, K, C) -> action tokens (B, K, 1, C)."""
        return self.mlp(multi_hot(actions)).unsqueeze(2)  # (B, K, 1, C)
