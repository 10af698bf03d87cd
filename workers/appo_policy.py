"""The APPO expert as a plain torch module, outside Sample Factory's training loop.

:class:`AppoPolicyNet` re-implements Sample Factory 2.1.1's ``ActorCriticSharedWeights`` for
``doom_deadly_corridor`` (its default Doom model): per-pixel running mean/var observation
normaliser (after /255, clipped to +-5), conv 8x8/4 -> 4x4/2 -> 3x3/2 (32, 64, 128 channels,
ELU), Linear 2304 -> 512 (ELU), one GRU layer of 512, a value head and 11 action logits split
3/3/3/2. :func:`convert_sample_factory_state` maps a Sample Factory checkpoint onto it;
:class:`BatchedAppoPolicy` keeps one GRU state per environment and samples (or takes argmax of)
each sub-action for many environments at once.

Two ways to compute it (``workers.policy_knobs.INFERENCE_MODES``):

* ``exact``, the default: the fp32 network eagerly and ``torch.multinomial``, the numerics every
  recorded dataset was made with, so a recipe replays byte for byte;
* ``fast`` (:class:`FastAppoPolicyNet`): bf16 convolutions and matmuls where the CPU runs bf16
  natively, channels-last, the normaliser as one multiply-add, and Gumbel-max sampling. Its logits
  differ from ``exact`` by ~1e-2 (bf16 rounding), so it samples other actions: a dataset records it.

Exported files hold only tensors and plain values, so they load with ``weights_only=True``.
"""

from __future__ import annotations

import copy
import dataclasses
import io
from pathlib import Path

import numpy as np
import torch
from torch import nn

from datasets.schema import ACTION_NVEC, OBS_SHAPE
from hardware.packed import Bf16Linear
from workers.policy_knobs import ActionMixing, check_inference_mode

NORM_EPS = 1e-5  # Sample Factory's _NORM_EPS
NORM_CLIP = 5.0  # Sample Factory's _DEFAULT_CLIP

# The Sample Factory settings this re-implementation reproduces; anything else is refused.
SUPPORTED_SF_CONFIG = {
    "encoder_conv_architecture": "convnet_simple",
    "encoder_conv_mlp_layers": [512],
    "nonlinearity": "elu",
    "rnn_type": "gru",
    "rnn_num_layers": 1,
    "decoder_mlp_layers": [],
    "normalize_input": True,
    "obs_subtract_mean": 0.0,
    "obs_scale": 255.0,
    "actor_critic_share_weights": True,
    "use_rnn": True,
}

# Sample Factory state-dict names -> ours (benchmarks load the expert into Sample Factory by it, reversed)
SF_TO_CORRIDOR = {
    "obs_normalizer.running_mean_std.running_mean_std.obs.running_mean": "obs_mean",
    "obs_normalizer.running_mean_std.running_mean_std.obs.running_var": "obs_var",
    "encoder.basic_encoder.enc.conv_head.0.weight": "conv.0.weight",
    "encoder.basic_encoder.enc.conv_head.0.bias": "conv.0.bias",
    "encoder.basic_encoder.enc.conv_head.2.weight": "conv.2.weight",
    "encoder.basic_encoder.enc.conv_head.2.bias": "conv.2.bias",
    "encoder.basic_encoder.enc.conv_head.4.weight": "conv.4.weight",
    "encoder.basic_encoder.enc.conv_head.4.bias": "conv.4.bias",
    "encoder.basic_encoder.enc.mlp_layers.0.weight": "fc.weight",
    "encoder.basic_encoder.enc.mlp_layers.0.bias": "fc.bias",
    "core.core.weight_ih_l0": "gru.weight_ih",
    "core.core.weight_hh_l0": "gru.weight_hh",
    "core.core.bias_ih_l0": "gru.bias_ih",
    "core.core.bias_hh_l0": "gru.bias_hh",
    "critic_linear.weight": "value.weight",
    "critic_linear.bias": "value.bias",
    "action_parameterization.distribution_linear.weight": "logits.weight",
    "action_parameterization.distribution_linear.bias": "logits.bias",
}


class AppoPolicyNet(nn.Module):
    def __init__(self, rnn_size: int = 512):
        super().__init__()
        self.rnn_size = rnn_size
        # Sample Factory keeps these in float64 but casts them to float32 before use: same result.
        self.register_buffer("obs_mean", torch.zeros(OBS_SHAPE))
        self.register_buffer("obs_var", torch.ones(OBS_SHAPE))
        self.conv = nn.Sequential(
            nn.Conv2d(3, 32, 8, stride=4), nn.ELU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ELU(),
            nn.Conv2d(64, 128, 3, stride=2), nn.ELU(),
        )
        self.fc = nn.Linear(128 * 3 * 6, 512)
        self.gru = nn.GRUCell(512, rnn_size)
        self.value = nn.Linear(rnn_size, 1)
        self.logits = nn.Linear(rnn_size, sum(ACTION_NVEC))

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.float() * (1.0 / 255.0)  # (B, 3, 72, 128)
        sigma = torch.sqrt(self.obs_var + NORM_EPS)
        return ((x - self.obs_mean) * (1.0 / sigma)).clamp(-NORM_CLIP, NORM_CLIP)

    def forward(self, obs: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs (B, 3, 72, 128) uint8, hidden (B, H) -> logits (B, 11), value (B,), new hidden (B, H)."""
        x = self.conv(self.normalize(obs))  # (B, 128, 3, 6)
        x = nn.functional.elu(self.fc(x.flatten(1)))  # (B, 512)
        h = self.gru(x, hidden)  # (B, H)
        return self.logits(h), self.value(h).squeeze(-1), h


class FastAppoPolicyNet(nn.Module):
    """:class:`AppoPolicyNet`'s function, computed for speed (``inference="fast"``).

    * normaliser: ``clamp(obs * scale + offset)`` in fp32 with ``scale = 1 / (255 sigma)`` and
      ``offset = -mean / sigma`` folded once, rounded once to the compute dtype;
    * the convolutions' weights channels-last (oneDNN then runs all three channels-last; turning
      the input itself channels-last cost more than it saved), and they and the Linear's and GRU's
      matmul weights cast once to ``dtype`` (bf16 where the CPU runs it natively: oneDNN's AMX
      kernels, the matmul weights prepacked for them, :class:`hardware.packed.Bf16Linear`, which
      gives the plain bf16 call's bits in about half its time at 16 envs; fp32 elsewhere);
    * the GRU's gates, its hidden state and the heads in fp32, so rounding does not pile up along
      an episode.
    """

    def __init__(self, net: AppoPolicyNet, dtype: torch.dtype = torch.bfloat16):
        super().__init__()
        self.rnn_size, self.dtype = net.rnn_size, dtype
        with torch.no_grad():
            sigma = torch.sqrt(net.obs_var.float() + NORM_EPS)
            self.register_buffer("scale", (1.0 / (255.0 * sigma))[None])  # (1, 3, 72, 128)
            self.register_buffer("offset", (-net.obs_mean.float() / sigma)[None])
            self.conv = copy.deepcopy(net.conv).to(dtype=dtype, memory_format=torch.channels_last)
            gru_ih = nn.Linear(net.gru.input_size, 3 * net.rnn_size)
            gru_hh = nn.Linear(net.rnn_size, 3 * net.rnn_size)
            for ours, w, b in ((gru_ih, net.gru.weight_ih, net.gru.bias_ih), (gru_hh, net.gru.weight_hh, net.gru.bias_hh)):
                ours.weight.copy_(w), ours.bias.copy_(b)
            matmul = Bf16Linear if dtype == torch.bfloat16 else (lambda linear: linear.to(dtype))
            self.fc, self.gru_ih, self.gru_hh = matmul(copy.deepcopy(net.fc)), matmul(gru_ih), matmul(gru_hh)
            self.value = copy.deepcopy(net.value).float()
            self.logits = copy.deepcopy(net.logits).float()
        self.requires_grad_(False)

    def forward(self, obs: torch.Tensor, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs (B, 3, 72, 128) uint8, hidden (B, H) fp32 -> logits (B, 11), value (B,), new hidden (B, H), all fp32."""
        x = torch.addcmul(self.offset, obs.float(), self.scale).clamp_(-NORM_CLIP, NORM_CLIP)  # (B, 3, 72, 128)
        x = self.conv(x.to(self.dtype))  # (B, 128, 3, 6); channels-last weights make oneDNN run the convs channels-last
        x = nn.functional.elu(self.fc(x.flatten(1)))  # (B, 512), flattened in (C, H, W) order as the exact net
        gi = self.gru_ih(x).float().chunk(3, dim=1)  # 3 x (B, H): reset, update, new
        gh = self.gru_hh(hidden.to(self.dtype)).float().chunk(3, dim=1)
        r = torch.sigmoid(gi[0] + gh[0])
        z = torch.sigmoid(gi[1] + gh[1])
        n = torch.tanh(gi[2] + r * gh[2])
        h = n + z * (hidden - n)  # (1 - z) n + z h, as torch's GRUCell
        return self.logits(h), self.value(h).squeeze(-1), h


def check_sample_factory_config(sf_config: dict) -> None:
    for key, expected in SUPPORTED_SF_CONFIG.items():
        if sf_config.get(key) != expected:
            raise ValueError(
                f"unsupported Sample Factory setting {key}={sf_config.get(key)!r}: the exported policy "
                f"re-implements {key}={expected!r} only"
            )


def convert_sample_factory_state(model_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Sample Factory actor-critic state dict -> :class:`AppoPolicyNet` state dict (returns normaliser dropped)."""
    missing = sorted(set(SF_TO_CORRIDOR) - set(model_state))
    if missing:
        raise ValueError(f"not a Sample Factory doom actor-critic checkpoint: missing {missing[:3]}")
    return {ours: model_state[theirs].detach().float().clone() for theirs, ours in SF_TO_CORRIDOR.items()}


def load_policy_net(source: Path | bytes) -> tuple[AppoPolicyNet, dict]:
    """An exported ``policy.pt`` (a path or its bytes) -> (net in eval mode, its metadata)."""
    blob = torch.load(io.BytesIO(source) if isinstance(source, bytes) else source, map_location="cpu", weights_only=True)
    net = AppoPolicyNet(rnn_size=int(blob["meta"]["rnn_size"]))
    net.load_state_dict(blob["state_dict"])
    net.eval()
    return net, blob["meta"]


@dataclasses.dataclass(frozen=True)
class PolicyInference:
    """How the expert's network and sampling are computed: resolved once where a job starts (so
    every worker computes alike), recorded in the dataset when not ``exact``."""

    mode: str = "exact"
    """exact (fp32 eager, torch.multinomial: the numerics of every recorded dataset) or fast"""
    bf16: bool = False
    """fast only: bf16 convolutions and matmuls (chosen where the CPU runs bf16 natively)"""
    reason: str = ""
    """why this precision (recorded with it)"""

    def __post_init__(self) -> None:
        check_inference_mode(self.mode)
        if self.bf16 and self.mode == "exact":
            raise ValueError("inference 'exact' is fp32 by definition; bf16 needs mode 'fast'")

    @property
    def precision(self) -> str:
        return "bf16" if self.bf16 else "fp32"

    def manifest_entry(self) -> dict | None:
        """What a dataset records (None for ``exact``, so older recipes keep their manifest hash)."""
        if self.mode == "exact":
            return None
        return {"mode": self.mode, "precision": self.precision, "reason": self.reason, "sampling": "gumbel-max"}


def resolve_inference(mode: str) -> PolicyInference:
    """``exact``, or ``fast`` in bf16 where this CPU runs it natively (fp32 elsewhere)."""
    if check_inference_mode(mode) == "exact":
        return PolicyInference()
    from hardware import native_cpu_bf16

    native, why = native_cpu_bf16()
    return PolicyInference("fast", native, why)


_PART_BOUNDS = np.cumsum((0, *ACTION_NVEC))  # the 11 logits' slices per sub-action


class BatchedAppoPolicy:
    """One network, one GRU state per environment; acts for all environments in one forward pass."""

    def __init__(
        self, net: AppoPolicyNet, num_envs: int, mixing: ActionMixing = ActionMixing(), seed: int = 0, policy_id: str = "appo",
        inference: PolicyInference = PolicyInference(),
    ):
        self.policy_id = policy_id
        self.inference = inference
        self.net = net if inference.mode == "exact" else FastAppoPolicyNet(net, torch.bfloat16 if inference.bf16 else torch.float32)
        self.mixing = mixing
        self.hidden = torch.zeros(num_envs, net.rnn_size)
        self.generator = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self._epsilon = np.full(num_envs, mixing.epsilon)
        # a stream of its own, so per-episode draws leave the action draws as they were
        self._episode_rng = np.random.default_rng([seed, 1])

    def reset(self, env_index: int) -> None:
        self.hidden[env_index].zero_()
        if self.mixing.episode_epsilons:
            self._epsilon[env_index] = self._episode_rng.choice(self.mixing.episode_epsilons)

    def episode_epsilon(self, env_index: int) -> float:
        """The epsilon of the episode now running in this env (recorded in the dataset)."""
        return float(self._epsilon[env_index])

    def observe(self, env_index: int, reward: float) -> None:
        pass

    @torch.inference_mode()
    def act(self, obs: np.ndarray, env_indices: np.ndarray | None = None) -> np.ndarray:
        """obs (B, 3, 72, 128) uint8 for the given envs (all by default) -> actions (B, 4) int64."""
        idx = np.arange(len(self.hidden)) if env_indices is None else np.asarray(env_indices)
        logits, _, h = self.net(torch.from_numpy(np.ascontiguousarray(obs)), self.hidden[idx])
        self.hidden[idx] = h
        actions = self._sample_exact(logits) if self.inference.mode == "exact" else self._sample_fast(logits.numpy())
        eps = self._epsilon[idx][:, None]  # (B, 1)
        if (eps > 0).any():
            replace = self.rng.random(actions.shape) < eps
            actions = np.where(replace, self.rng.integers(0, ACTION_NVEC, size=actions.shape), actions)
        return actions

    def _sample_exact(self, logits: torch.Tensor) -> np.ndarray:
        parts = torch.split(logits, ACTION_NVEC, dim=1)
        if self.mixing.greedy:
            actions = torch.stack([p.argmax(dim=1) for p in parts], dim=1)
        else:
            actions = torch.stack(
                [torch.multinomial(torch.softmax(p / self.mixing.temperature, dim=1), 1, generator=self.generator)[:, 0] for p in parts],
                dim=1,
            )
        return actions.numpy()

    def _sample_fast(self, logits: np.ndarray) -> np.ndarray:
        """Gumbel-max: argmax(logits / T + Gumbel noise) per sub-action is a draw from softmax(logits / T),
        one numpy call for all 11 logits instead of a softmax and a multinomial per sub-action."""
        if not self.mixing.greedy:
            logits = logits / self.mixing.temperature + self.rng.gumbel(size=logits.shape)
        return np.stack([logits[:, a:b].argmax(axis=1) for a, b in zip(_PART_BOUNDS[:-1], _PART_BOUNDS[1:])], axis=1)


def make_batched_policy(net: AppoPolicyNet | None, num_envs: int, mixing: ActionMixing = ActionMixing(), *, seed: int = 0,
                        policy_id: str = "appo", inference: PolicyInference = PolicyInference()):
    """The batched player of an APPO network, or the uniform-random floor when ``net`` is None: the
    one place in ``workers`` that turns a policy into something that plays."""
    from workers.episodes import RandomBatchedPolicy  # (episodes steps the env; this module needs no env)

    if net is None:
        return RandomBatchedPolicy(seed)
    return BatchedAppoPolicy(net, num_envs, mixing, seed=seed, policy_id=policy_id, inference=inference)
