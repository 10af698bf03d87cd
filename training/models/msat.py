"""M-SAT action tokeniser: one token per sub-action, each concatenated with its step's state token.

Thesis 6.4.3: one-hot each sub-action, concatenate the state token (B, K, C) to each, and pass
the (C + 11)-wide vectors through one shared 2-layer MLP -> (B, K, 4, C).
"""

from __future__ import annotations

import torch
from torch import nn

from training.models.onehot import per_subaction_one_hot


class MsatActionTokenizer(nn.Module):
    n_tokens = 4

    def __init__(self, d_model: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d_model + 11, d_model), nn.GELU(), nn.Linear(d_model, d_model))

    def forward(self, actions: torch.Tensor, state_tokens: torch.Tensor) -> torch.Tensor:
        """actions (B, K, 4) int64, state tokens (B, K, C) -> action tokens (B, K, 4, C)."""
        one_hot = per_subaction_one_hot(actions)  # (B, K, 4, 11)
        states = state_tokens.unsqueeze(2).expand(-1, -1, one_hot.shape[2], -1)  # (B, K, 4, C)
        return self.mlp(torch.cat([states, one_hot], dim=-1))  # (B, K, 4, C)
