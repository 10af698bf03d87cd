"""Playing a Decision Transformer: a batched policy that keeps each environment's context.

Return-to-go starts at the target and is decreased by each (scaled) reward; the context is the
last K steps; the last step holds only the return-to-go and the state. The global timestep fed
to the model is the context's first step, as in training on dt-atari windows (the original
code fed the current step at evaluation, unlike in training). Environments whose contexts
have the same length are run in one forward pass, so no padding ever shifts positions.

Each frame goes through the CNN once: the context keeps state embeddings, not frames, so a step
costs one CNN pass (for the new frame) plus one transformer pass. With ``num_envs=1`` this is the
server's per-session state.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from pathlib import Path

import numpy as np
import torch

from datasets.schema import ACTION_NVEC
from training.models import DecisionTransformer


class DecisionTransformerPolicy:
    def __init__(self, model: DecisionTransformer, num_envs: int, target_return: float, *, greedy: bool = False,
                 seed: int = 0, policy_id: str = "decision-transformer", device: str = "cpu"):
        self.model = model.eval()
        self.policy_id = policy_id
        self.target = float(target_return)
        self.greedy = greedy
        self.device = torch.device(device)
        self.generator = torch.Generator().manual_seed(seed)
        K = model.cfg.context_len
        self._states = [deque(maxlen=K) for _ in range(num_envs)]  # (d_model,) embeddings
        self._actions = [deque(maxlen=K) for _ in range(num_envs)]
        self._rtg = [deque(maxlen=K) for _ in range(num_envs)]
        self._t = [deque(maxlen=K) for _ in range(num_envs)]
        self._return_to_go = np.full(num_envs, self.target)
        self._step = np.zeros(num_envs, np.int64)

    def reset(self, env_index: int) -> None:
        for buf in (self._states, self._actions, self._rtg, self._t):
            buf[env_index].clear()
        self._return_to_go[env_index] = self.target
        self._step[env_index] = 0

    def observe(self, env_index: int, reward: float) -> None:
        self._return_to_go[env_index] -= reward

    @torch.inference_mode()
    def act(self, obs: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        out = np.zeros((len(env_indices), 4), np.int64)
        embedded = self.model.encode_states(torch.from_numpy(np.ascontiguousarray(obs))[:, None].to(self.device))[:, 0]  # (n, C)
        for j, i in enumerate(env_indices.tolist()):
            self._states[i].append(embedded[j])
            self._rtg[i].append(self._return_to_go[i])
            self._t[i].append(self._step[i])
            self._actions[i].append(np.zeros(4, np.int64))  # placeholder for the action being chosen
        groups: dict[int, list[int]] = {}
        for j, i in enumerate(env_indices.tolist()):
            groups.setdefault(len(self._states[i]), []).append(j)
        for _, rows in groups.items():
            envs = [int(env_indices[j]) for j in rows]
            rtg = torch.tensor(np.array([list(self._rtg[i]) for i in envs]), dtype=torch.float32)[..., None]  # (b, L, 1)
            states = torch.stack([torch.stack(list(self._states[i])) for i in envs])  # (b, L, C)
            a = torch.from_numpy(np.stack([np.stack(self._actions[i]) for i in envs]))  # (b, L, 4)
            t = torch.tensor([[self._t[i][0]] for i in envs], dtype=torch.int64)  # (b, 1)
            logits = self.model(rtg.to(self.device), None, a.to(self.device), t.to(self.device), inference=True, states=states)
            last = logits[:, -1].float().cpu()  # (b, 11)
            parts = torch.split(last, ACTION_NVEC, dim=-1)
            if self.greedy:
                chosen = torch.stack([p.argmax(-1) for p in parts], -1)
            else:
                chosen = torch.stack([torch.multinomial(torch.softmax(p, -1), 1, generator=self.generator)[:, 0] for p in parts], -1)
            for row, i, action in zip(rows, envs, chosen.numpy()):
                out[row] = action
                self._actions[i][-1] = action
        for i in env_indices.tolist():
            self._step[i] += 1
        return out


@dataclasses.dataclass(frozen=True)
class DecisionTransformerSource:
    """A picklable recipe for a :class:`DecisionTransformerPolicy`: parallel evaluation sends it to
    worker processes, which load the run's checkpoint there."""

    run_dir: str
    target_rtg: float
    seed: int = 0
    greedy: bool = False

    def __call__(self, num_envs: int, worker: int = 0) -> DecisionTransformerPolicy:
        from training.train import load_model

        model, cfg = load_model(Path(self.run_dir) / "model.pt")
        return DecisionTransformerPolicy(model, num_envs, self.target_rtg, greedy=self.greedy, seed=self.seed * 1000 + worker,
                                         policy_id=f"dt-{cfg.model.variant}-{cfg.model.pe}")
