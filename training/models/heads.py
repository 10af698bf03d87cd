"""The action heads: which sub-actions each categorical head predicts jointly, and the mapping
between (turn, move, strafe, attack) actions and the heads' joint values.

A head over the group of dimensions (d1, d2) with sizes (n1, n2) has n1 * n2 classes; the joint
value of an action is ``a_d1 * n2 + a_d2`` (mixed radix, the first dimension most significant, so
a row-major reshape of the head's probabilities to (n1, n2) gives the joint table). Baseline, MAT
and M-SAT have one head per sub-action (groups of one: the joint value is the sub-action itself);
variant grouped has one head per group.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch.nn import functional as F

from datasets.schema import ACTION_NVEC


class _IndexTensors(NamedTuple):
    stride: torch.Tensor  # (4,) each dimension's place value in its head's joint value
    nvec: torch.Tensor  # (4,) each dimension's size
    group_of: torch.Tensor  # (4,) each dimension's head
    columns: torch.Tensor  # (G, widest) each head's logit columns, padded with the column past the end


class ActionHeads:
    def __init__(self, groups: tuple[tuple[int, ...], ...]):
        dims = sorted(d for g in groups for d in g)
        assert dims == list(range(len(ACTION_NVEC))), f"groups {groups} are not a partition of the {len(ACTION_NVEC)} sub-actions"
        self.groups = tuple(tuple(g) for g in groups)
        self.sizes = tuple(math.prod(ACTION_NVEC[d] for d in g) for g in self.groups)  # classes per head
        self._group_of = [0] * len(ACTION_NVEC)  # the head each dimension belongs to
        self._stride = [0] * len(ACTION_NVEC)  # its place value in that head's joint value
        for h, group in enumerate(self.groups):
            stride = 1
            for d in reversed(group):
                self._group_of[d], self._stride[d] = h, stride
                stride *= ACTION_NVEC[d]
        # groups of one in dimension order (baseline, MAT, M-SAT): a joint value is its sub-action
        self._identity = self.groups == tuple((d,) for d in range(len(ACTION_NVEC)))
        # each head's columns of the logits side by side, padded to the widest head with the column
        # past the end (which argmax fills with -inf)
        starts = [sum(self.sizes[:h]) for h in range(len(self.sizes))]
        self._columns = torch.tensor([[s + i if i < n else sum(self.sizes) for i in range(max(self.sizes))]
                                      for s, n in zip(starts, self.sizes)])
        self._on_device: dict[torch.device, _IndexTensors] = {}

    def _tensors(self, device: torch.device) -> _IndexTensors:
        """The index tensors on ``device``, made once (making them cost ~10 us a call)."""
        if device not in self._on_device:
            self._on_device[device] = _IndexTensors(*(t.to(device) for t in (
                torch.tensor(self._stride), torch.tensor(ACTION_NVEC), torch.tensor(self._group_of), self._columns)))
        return self._on_device[device]

    def targets(self, actions: torch.Tensor) -> torch.Tensor:
        """(..., 4) int64 sub-actions -> (..., G) int64 joint values, one per head."""
        t = self._tensors(actions.device)
        member = F.one_hot(t.group_of, len(self.groups))  # (4, G)
        return ((actions * t.stride).unsqueeze(-1) * member).sum(-2)  # (..., G)

    def decode(self, joint: torch.Tensor) -> torch.Tensor:
        """(..., G) joint values, each one of its head's classes -> (..., 4) sub-actions."""
        if self._identity:
            return joint
        t = self._tensors(joint.device)
        return (joint[..., t.group_of] // t.stride) % t.nvec  # (..., 4)

    def split(self, logits: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(..., sum(sizes)) -> one (..., size) tensor of logits per head."""
        return torch.split(logits, self.sizes, dim=-1)

    def argmax(self, logits: torch.Tensor) -> torch.Tensor:
        """(..., sum(sizes)) logits -> (..., 4) sub-actions of each head's most likely joint value (the
        first, on a tie). One argmax over the heads side by side, padded with -inf to the widest:
        an argmax per head and a stack cost ~4x its ~12 us a call (a player's greedy step)."""
        padded = F.pad(logits, (0, 1), value=float("-inf"))[..., self._tensors(logits.device).columns]  # (..., G, widest)
        return self.decode(padded.argmax(-1))

    def marginals(self, probs: list[torch.Tensor]) -> list[torch.Tensor]:
        """Per-head (b, size) joint probabilities -> the (b, n_d) probabilities of each of the 4 sub-actions."""
        out: list[torch.Tensor | None] = [None] * len(ACTION_NVEC)
        for group, p in zip(self.groups, probs):
            table = p.reshape(p.shape[0], *(ACTION_NVEC[d] for d in group))  # (b, n_d1, n_d2, ...)
            for axis, d in enumerate(group):
                others = [1 + a for a in range(len(group)) if a != axis]
                out[d] = table.sum(dim=others) if others else table
        return out
