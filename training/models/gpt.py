"""The Decision Transformer: a GPT trunk over (return-to-go, state, action token(s)) per step.

minGPT/nanoGPT style: pre-LayerNorm blocks, causal self-attention through
``scaled_dot_product_attention``, GELU MLP. Per step the tokens are [rtg, state, a_1..a_n] with
n = 1 (baseline), 4 (mat, msat) or the number of groups (grouped); actions are predicted from the
output at each step's state token, i.e. before that step's action tokens, by categorical heads
(``training.models.heads``): 4 split 3/3/3/2, or for variant grouped one per group over its joint
values. The tokeniser is the variant's entry in ``training.config.TOKENIZERS``.

On CPU, training takes two faster routes with the same maths (measured in
``benchmarks/bench_training.py``): dropout draws its keep-mask from 16 random bits per element
(``p`` rounded to 1/65536) instead of ``bernoulli_``, and attention with attention dropout is
written out (scaled_dot_product_attention falls back to its slow math kernel when dropout is on).
The state CNN takes the uint8 frames straight to the compute dtype (0..255 is exact in bf16),
with the 1/255 scaling folded into the first convolution, in channels-last layout.

Position encoding (``pe``):
* ``standard``: as the original DT, a global timestep embedding (of the window's first timestep
  in dt-atari windows, per step otherwise) added to every token, plus a learned position
  embedding over the context's token positions;
* ``none``: no position information at all;
* ``action-fourier``: ``standard`` plus fixed Fourier (sinusoidal) vectors, one per action-token
  index (sub-action, or group for variant grouped), added to the action tokens; refused where a
  step has one action token.
"""

from __future__ import annotations

import importlib
import math

import torch
from torch import nn
from torch.nn import functional as F

from datasets.schema import OBS_SHAPE
from training.config import TOKENIZERS, ModelConfig
from training.models.heads import ActionHeads


def action_tokenizer(cfg: ModelConfig) -> nn.Module:
    """The variant's tokeniser from the registry; a variant with groups gets them as dimension indices."""
    module, _, name = TOKENIZERS[cfg.variant].cls.partition(":")
    cls = getattr(importlib.import_module(module), name)
    tokenizer = cls(cfg.d_model, cfg.head_groups) if cfg.groups else cls(cfg.d_model)
    assert tokenizer.n_tokens == cfg.action_tokens, f"{name} makes {tokenizer.n_tokens} tokens, the config says {cfg.action_tokens}"
    return tokenizer


def cpu_dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    """Inverted dropout with a keep-mask from 16 random bits per element: P(keep) = 1 - p to 2**-16.

    ``bernoulli_`` costs ~10 ns per element on CPU; 64-bit ``random_`` viewed as four 16-bit
    draws costs a tenth of that. The draws come from torch's CPU generator, so
    ``torch.manual_seed`` and ``torch.get_rng_state`` cover them."""
    return x * _keep_mask(x.shape, p).to(x.dtype) * (1.0 / (1.0 - p))


def _keep_mask(shape: torch.Size, p: float) -> torch.Tensor:
    n = math.prod(shape)
    bits = torch.empty((n + 3) // 4, dtype=torch.int64).random_(-(2**63), None)  # (n/4,) 64 random bits each
    return bits.view(torch.int16)[:n].view(shape) >= round(-32768 + p * 65536)  # int16 uniform on [-32768, 32767]


class Dropout(nn.Dropout):
    """``nn.Dropout`` that takes :func:`cpu_dropout` on CPU."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if x.device.type != "cpu":
            return F.dropout(x, self.p, True)
        return cpu_dropout(x, self.p)


def attention_with_dropout(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, attn_mask: torch.Tensor | None, p: float) -> torch.Tensor:
    """Causal attention with dropout on the weights, written out: (B, nh, T, hs) -> (B, nh, T, hs).

    The (T, T) weights are the big tensors here, so they are touched as few times as possible:
    scale and causal mask go into one ``baddbmm``; under autocast the softmax stays in the
    matmul's dtype (it accumulates in fp32 inside), and the dropout's 1/(1-p) is applied to the
    (T, hs) output instead of the (T, T) weights."""
    B, nh, T, hs = q.shape
    if attn_mask is None:
        bias = torch.zeros(T, T, dtype=q.dtype, device=q.device).masked_fill_(
            ~torch.ones(T, T, dtype=torch.bool, device=q.device).tril(), float("-inf"))  # (T, T)
        att = torch.baddbmm(bias, q.reshape(B * nh, T, hs), k.reshape(B * nh, T, hs).transpose(1, 2),
                            alpha=1.0 / math.sqrt(hs)).view(B, nh, T, T)
    else:
        att = ((q * (1.0 / math.sqrt(hs))) @ k.transpose(-2, -1)).masked_fill(~attn_mask, float("-inf"))  # (B, nh, T, T)
    with torch.autocast(q.device.type, enabled=False):
        att = torch.softmax(att, dim=-1)
    keep = _keep_mask(att.shape, p).to(att.dtype)  # (B, nh, T, T) of 0 and 1
    return ((att * keep) @ v) * (1.0 / (1.0 - p))


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.attn_pdrop = cfg.attn_pdrop
        self.resid_drop = Dropout(cfg.resid_pdrop)
        self.record: list | None = None  # analysis (training.attention): a list that each forward appends to

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None, last_query_only: bool = False) -> torch.Tensor:
        """(B, T, C) -> (B, T, C); with ``last_query_only``, (B, 1, C): the last token's output alone
        (it attends to every key, so causality needs no mask; the keys and values are still all computed)."""
        B, T, C = x.shape
        q, k, v = self.qkv(x).split(C, dim=2)
        q, k, v = (t.view(B, T, self.n_head, C // self.n_head).transpose(1, 2) for t in (q, k, v))  # (B, nh, T, hs)
        dropout = self.attn_pdrop if self.training else 0.0
        if last_query_only:
            assert self.record is None and dropout == 0.0, "last_query_only is for inference, not analysis or training"
            q = q[:, :, -1:]  # (B, nh, 1, hs)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=None if attn_mask is None else attn_mask[..., -1:, :])
            return self.proj(y.transpose(1, 2).reshape(B, 1, C))  # (B, 1, C)
        if self.record is not None:
            y = self._recorded_attention(q, k, v, attn_mask)
        elif dropout > 0.0 and x.device.type == "cpu":
            y = attention_with_dropout(q, k, v, attn_mask, dropout)
        elif attn_mask is None:
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=dropout, is_causal=True)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout)
        y = y.transpose(1, 2).contiguous().view(B, T, C)  # (B, T, C)
        return self.resid_drop(self.proj(y))

    def _recorded_attention(self, q, k, v, attn_mask):
        """The analysis path (eval mode, no dropout): attention written out, and recorded per head:
        the weights (B, nh, T, T) and the norm of each key's value after the output projection,
        ||v_j W_O^h|| (B, nh, T) (Kobayashi et al. 2020: a key's contribution is alpha_ij times it)."""
        B, nh, T, hs = q.shape
        scores = (q.float() @ k.float().transpose(-2, -1)) / math.sqrt(hs)
        allowed = torch.ones(T, T, dtype=torch.bool, device=q.device).tril() if attn_mask is None else attn_mask
        weights = torch.softmax(scores.masked_fill(~allowed, float("-inf")), dim=-1)  # (B, nh, T, T)
        w_o = self.proj.weight.float().view(-1, nh, hs)  # (C, nh, hs): the head-h slice of the output projection
        value_out = torch.einsum("bhjd,chd->bhjc", v.float(), w_o)  # (B, nh, T, C)
        self.record.append({"weights": weights.detach(), "value_norms": value_out.norm(dim=-1).detach()})
        return (weights @ v.float()).to(v.dtype)


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.d_model, 4 * cfg.d_model), nn.GELU(), nn.Linear(4 * cfg.d_model, cfg.d_model), Dropout(cfg.resid_pdrop)
        )

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None, last_query_only: bool = False) -> torch.Tensor:
        """(B, T, C) -> (B, T, C), or (B, 1, C) for the last token alone (see CausalSelfAttention)."""
        y = self.attn(self.ln_1(x), attn_mask, last_query_only)
        x = (x[:, -1:] if last_query_only else x) + y
        return x + self.mlp(self.ln_2(x))


def fourier_positions(n: int, d: int) -> torch.Tensor:
    """(n, d) sinusoidal position vectors for indices 0..n-1."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(n, d)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq)
    return pe


class DecisionTransformer(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        C, K, tps = cfg.d_model, cfg.context_len, cfg.tokens_per_step
        # the original DT's Atari state encoder, on 3 x 72 x 128 frames
        self.state_encoder = nn.Sequential(
            nn.Conv2d(3, 32, 8, stride=4), nn.ReLU(inplace=True),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(inplace=True),
            nn.Flatten(), nn.Linear(64 * 5 * 12, C), nn.Tanh(),
        )
        self.rtg_encoder = nn.Sequential(nn.Linear(1, C), nn.Tanh())
        self.action_tokenizer = action_tokenizer(cfg)
        if cfg.pe != "none":
            self.global_pos_emb = nn.Embedding(cfg.max_timestep, C)
            self.pos_emb = nn.Parameter(torch.zeros(1, K * tps, C))
        if cfg.pe == "action-fourier":
            self.register_buffer("action_pe", fourier_positions(cfg.action_tokens, C), persistent=False)
        self.drop = Dropout(cfg.embd_pdrop)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(C)
        self.heads = ActionHeads(cfg.head_groups)
        self.head = nn.Linear(C, sum(self.heads.sizes), bias=False)
        self.apply(self._init_weights)
        self.state_encoder.to(memory_format=torch.channels_last)
        self.frozen_first_conv: torch.Tensor | None = None  # see freeze_first_conv
        # how the training drew its context windows (TrainConfig.sampler_mode, set where a model is trained
        # or loaded): the players present a context as those windows were (training.dt_player)
        self.windows = "dt-atari"

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)

    def forward(
        self,
        returns_to_go: torch.Tensor,  # (B, K, 1) float
        obs: torch.Tensor,  # (B, K, 3, 72, 128) uint8
        actions: torch.Tensor,  # (B, K, 4) int64; the last step's are ignored when inference=True
        timesteps: torch.Tensor,  # (B, 1) or (B, K) int64
        mask: torch.Tensor | None = None,  # (B, K) bool, False on left padding
        inference: bool = False,
        states: torch.Tensor | None = None,  # (B, K, C) from encode_states, instead of obs (obs may be None)
        last_step_only: bool = False,  # with inference: only the last step's logits, (B, 1, ...)
    ) -> torch.Tensor:
        """Logits (B, K, sum of head sizes: 11, or the groups' joint sizes) read at each step's state token.

        ``last_step_only`` (serving: only the action being chosen is wanted) runs the last block for the
        last token alone, the last step's state token, and returns (B, 1, ...): the same logits as
        ``[:, -1:]`` of the full pass up to float rounding, ~10% less work for a cpu-preset model."""
        cfg = self.cfg
        if states is None:
            states = self.encode_states(obs)
        B, K = states.shape[:2]
        C, tps = cfg.d_model, cfg.tokens_per_step
        assert K <= cfg.context_len, f"context of {K} steps exceeds the model's {cfg.context_len}"
        rtgs = self.rtg_encoder(returns_to_go.float())  # (B, K, C)
        acts = self.action_tokenizer(actions, states)  # (B, K, n, C)
        if cfg.pe == "action-fourier":
            acts = acts + self.action_pe  # (n, C) broadcast
        tokens = torch.cat([rtgs.unsqueeze(2), states.unsqueeze(2), acts], dim=2).reshape(B, K * tps, C)  # (B, T, C)
        if cfg.pe != "none":
            if timesteps.shape[1] == 1:
                glob = self.global_pos_emb(timesteps.clamp(max=cfg.max_timestep - 1))  # (B, 1, C)
            else:
                glob = self.global_pos_emb(timesteps.clamp(max=cfg.max_timestep - 1)).repeat_interleave(tps, dim=1)  # (B, T, C)
            tokens = tokens + glob + self.pos_emb[:, : K * tps]
        if inference:  # the last step holds the return-to-go and the state only
            tokens = tokens[:, : K * tps - cfg.action_tokens]
        T = tokens.shape[1]
        attn_mask = None
        if mask is not None and not bool(mask.all()):
            keep = mask.repeat_interleave(tps, dim=1)[:, :T]  # (B, T)
            causal = torch.ones(T, T, dtype=torch.bool, device=states.device).tril()
            attn_mask = causal & keep[:, None, None, :]  # (B, 1, T, T)
            attn_mask = attn_mask | torch.eye(T, dtype=torch.bool, device=states.device)  # padded queries see themselves
        x = self.drop(tokens)
        if last_step_only:
            assert inference, "last_step_only needs inference=True: the last token is then the last step's state token"
            for block in self.blocks[:-1]:
                x = block(x, attn_mask)
            return self.head(self.ln_f(self.blocks[-1](x, attn_mask, last_query_only=True)))  # (B, 1, sum(heads.sizes))
        for block in self.blocks:
            x = block(x, attn_mask)
        x = self.ln_f(x)  # (B, T, C)
        state_positions = torch.arange(K, device=states.device) * tps + 1
        return self.head(x[:, state_positions])  # (B, K, sum(heads.sizes))

    def encode_states(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, K, 3, 72, 128) uint8 frames -> (B, K, d_model) state tokens (before position encoding)."""
        B, K = obs.shape[:2]
        device = obs.device.type
        conv1 = self.state_encoder[0]
        # the autocast dtype, else the weights' (fp32; bf16 in a serving copy, training.dt_player.serving_model)
        dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else conv1.weight.dtype
        # (BK, 3, 72, 128); frames sampled from memory are channels-last already, so this is one plain conversion
        x = obs.reshape(B * K, *OBS_SHAPE).to(dtype).contiguous(memory_format=torch.channels_last)
        weight = self.frozen_first_conv if self.frozen_first_conv is not None else conv1.weight * (1.0 / 255.0)
        x = F.conv2d(x, weight, conv1.bias, stride=conv1.stride)  # = conv1(obs / 255)
        return self.state_encoder[1:](x).view(B, K, self.cfg.d_model)

    def freeze_first_conv(self) -> None:
        """Fold the frames' 1/255 into conv1's weight once, for a copy whose weights no longer change
        (serving): the same tensor ``encode_states`` would compute at every call (~0.14 ms of a
        one-frame encoding). A model that trains must not be frozen."""
        self.frozen_first_conv = (self.state_encoder[0].weight * (1.0 / 255.0)).detach()

    def loss(self, logits: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Sum of the heads' cross-entropies (the action's negative log-likelihood, whatever the grouping),
        averaged over the real (unpadded) steps."""
        total = 0.0
        weights = None if mask is None else mask.float().flatten()
        targets = self.heads.targets(actions)  # (B, K, heads)
        for j, part in enumerate(self.heads.split(logits)):
            ce = F.cross_entropy(part.reshape(-1, part.shape[-1]), targets[..., j].reshape(-1), reduction="none")
            total = total + (ce.mean() if weights is None else (ce * weights).sum() / weights.sum().clamp(min=1))
        return total

    def param_groups(self, weight_decay: float) -> list[dict]:
        """AdamW groups: decay on Linear/Conv weight matrices only (no biases, norms, embeddings)."""
        decay, no_decay = [], []
        for module in self.modules():
            for name, p in module.named_parameters(recurse=False):
                if name == "weight" and isinstance(module, (nn.Linear, nn.Conv2d)):
                    decay.append(p)
                else:
                    no_decay.append(p)
        return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
