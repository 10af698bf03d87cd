"""Playing a Decision Transformer: a batched policy that keeps each environment's context.

Return-to-go starts at the target and is decreased by each (scaled) reward; the context is the
last K steps; the last step holds only the return-to-go and the state. A context is shown to the
model as its training windows were (``model.windows``, the training's sampler mode):
* dt-atari: unpadded, and the global timestep fed is the context's first step, as in training (the
  original code fed the current step at evaluation, unlike in training). Environments whose
  contexts have the same length are run in one forward pass, so no padding ever shifts positions;
* episode: left-padded to K, masked, with every step's timestep (as the original's gym code played).

Each frame goes through the CNN once: the context keeps state embeddings, not frames, so a step
costs one CNN pass (for the new frame) plus one transformer pass. With ``num_envs=1`` this is the
server's per-session state.

The model's heads (``model.heads``) say how its logits become an action: 4 per-sub-action heads,
or for variant grouped one head per group whose joint choice is decoded back to sub-actions; the
per-sub-action probabilities reported are then the joint distribution's marginals.

The server steps many one-environment players of one model together (:func:`act_together`: its
concurrent sessions in one CNN pass and one transformer pass per context length) and answers
several stateless contexts at once (:func:`act_on_contexts`); each player or request still
chooses with its own generator, so an action does not depend on what it was batched with.
They run in a frozen copy of the model (:func:`serving_model`; with ``bf16=True`` one that computes
what bf16 autocast would, without its per-op cost); its one-frame CNN pass and, at the full context,
its transformer pass run as traced graphs (:func:`encode_frames`, :func:`last_step_logits`), which
release the GIL, so batches run side by side on the cores;
evaluation keeps :meth:`DecisionTransformerPolicy.act` in fp32, so recorded results stand.
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import warnings
import weakref
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from datasets.schema import ACTION_NVEC
from hardware.packed import Bf16Linear, packed_weights
from training.config import AUTO_TARGET, given_target_rtg
from training.models import DecisionTransformer
from training.models.heads import ActionHeads


AUTO = AUTO_TARGET


def resolve_target_rtg(target_rtg: float | str | None, data_return_max: float) -> tuple[float, str]:
    """The initial return-to-go to play with, and where it comes from.

    ``"auto"`` (or None) is the training data's best episode return, the thesis' choice; a number
    is taken as given (``training.config.given_target_rtg``, which the CLI checks its flag with). The
    one place this is decided: the CLI, the jobs, the sessions, the experiment and ``/v1/act`` all
    call it."""
    value = given_target_rtg(target_rtg)
    if value is None:
        return float(data_return_max), "max episode return of the training data"
    return value, "given"


def choose_actions(heads: ActionHeads, last_logits: torch.Tensor, greedy: bool,
                   generator: torch.Generator | None = None, *,
                   probabilities: bool = True) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """(b, sum of head sizes) logits of the last step -> (b, 4) sub-actions (each head's argmax or a
    sample of it, decoded) and the 4 per-sub-action probability vectors, or None without
    ``probabilities`` (a player's step, which reports none: a greedy one then takes no softmax)."""
    logits = last_logits.float()
    probs = None if greedy and not probabilities else [torch.softmax(p, -1) for p in heads.split(logits)]
    if greedy:
        chosen = heads.argmax(logits)
    else:
        chosen = heads.decode(torch.stack([torch.multinomial(p, 1, generator=generator)[:, 0] for p in probs], -1))
    return chosen, heads.marginals(probs) if probabilities else None


@dataclasses.dataclass(frozen=True)
class Context:
    """A whole context for a stateless query: ``n`` frames and the ``n - 1`` actions and rewards between them."""

    frames: np.ndarray  # (n, 3, 72, 128) uint8
    actions: np.ndarray  # (n - 1, 4) int64
    rewards: np.ndarray  # (n - 1,) float
    target_rtg: float
    timestep: int = 0
    greedy: bool = True

    def check(self, context_len: int) -> None:
        n = len(self.frames)
        if not 1 <= n <= context_len:
            raise ValueError(f"give 1 to {context_len} frames (the model's context), got {n}")
        if len(self.actions) != n - 1 or len(self.rewards) != n - 1:
            raise ValueError(f"give {n - 1} actions and {n - 1} rewards for {n} frames (one per frame but the last)")


@torch.inference_mode()
def act_on_context(model: DecisionTransformer, frames: np.ndarray, actions: np.ndarray, rewards: np.ndarray, *,
                   target_rtg: float, timestep: int = 0, greedy: bool = True,
                   generator: torch.Generator | None = None, bf16: bool = False) -> tuple[list[int], list[list[float]]]:
    """The action for the last of ``n`` frames, given the ``n - 1`` actions and rewards between them.

    Stateless: one forward pass over the whole context (what ``/v1/act`` answers); the return-to-go
    starts at ``target_rtg`` and drops by each reward, as in :class:`DecisionTransformerPolicy`."""
    context = Context(frames, actions, rewards, target_rtg, timestep, greedy)
    return act_on_contexts(model, [context], generator=generator, bf16=bf16)[0]


@torch.inference_mode()
def act_on_contexts(model: DecisionTransformer, contexts: Sequence[Context], *, generator: torch.Generator | None = None,
                    bf16: bool = False) -> list[tuple[list[int], list[list[float]]]]:
    """:func:`act_on_context` for several contexts: one forward pass per context length."""
    for c in contexts:
        c.check(model.cfg.context_len)
    net = serving_model(model, bf16)
    out: list = [None] * len(contexts)
    for n, rows in _rows_by_length([len(c.frames) for c in contexts]).items():
        rtg = np.stack([c.target_rtg - np.concatenate([[0.0], np.cumsum(np.asarray(c.rewards, np.float64))])
                        for c in (contexts[j] for j in rows)])  # (b, n)
        a = np.stack([np.concatenate([np.asarray(contexts[j].actions, np.int64).reshape(n - 1, len(ACTION_NVEC)),
                                      np.zeros((1, len(ACTION_NVEC)), np.int64)]) for j in rows])  # (b, n, 4)
        frames = np.stack([np.ascontiguousarray(contexts[j].frames) for j in rows])  # (b, n, 3, 72, 128)
        inputs = [torch.tensor(rtg, dtype=torch.float32)[..., None], torch.from_numpy(frames), torch.from_numpy(a)]
        mask = None
        if _padded(model):  # every step's timestep, the context left-padded to K as the training's episode windows
            t = torch.tensor([[int(contexts[j].timestep) + k for k in range(n)] for j in rows])  # (b, n)
            pad = model.cfg.context_len - n
            inputs = [_left_padded(x, pad) for x in (*inputs, t)]
            mask = (torch.arange(model.cfg.context_len) >= pad)[None].expand(len(rows), -1)
        else:
            inputs.append(torch.tensor([[int(contexts[j].timestep)] for j in rows]))  # (b, 1)
        logits = net(*inputs, mask, inference=True, last_step_only=True)[:, -1]  # (b, sum of head sizes)
        for row, j in enumerate(rows):  # each context chooses alone: its draw does not depend on the batch
            chosen, probs = choose_actions(model.heads, logits[row:row + 1], contexts[j].greedy, generator)
            out[j] = (chosen[0].tolist(), [p[0].tolist() for p in probs])
    return out


_SERVING: "weakref.WeakKeyDictionary[DecisionTransformer, dict[bool, DecisionTransformer]]" = weakref.WeakKeyDictionary()
_SERVING_LOCK = threading.Lock()  # the server runs batches of one model side by side
_SERVING_COPIES: "weakref.WeakSet[DecisionTransformer]" = weakref.WeakSet()  # frozen: their weights never change
_PACKED: "weakref.WeakKeyDictionary[DecisionTransformer, tuple[torch.Tensor, ...]]" = weakref.WeakKeyDictionary()


def serving_model(model: DecisionTransformer, bf16: bool) -> DecisionTransformer:
    """The model as the server runs it: a frozen copy (made once per model and precision) whose
    passes are traced (:func:`_through_trace`), with conv1's frames' 1/255 folded in once.

    In fp32 it computes exactly what the model computes. For bf16 it computes what the model
    computes under bf16 autocast, without autocast: its Linear and Conv weights are bf16 (cast
    once: casting them per step cost ~1 ms of a 5 ms cpu-preset step), each Linear casts its input
    to bf16 as autocast would (:class:`hardware.packed.Bf16Linear`: weights prepacked for oneDNN
    where this torch has that, in the traced graphs too), LayerNorms and embeddings stay fp32. Same
    logits as the autocast pass, bit for bit (tested), ~15% less time per cpu-preset step (no
    autocast dispatch), and ~10% less again since the traced graphs run the packed weights too
    (3.64 -> 3.29 ms a step in one sitting)."""
    with _SERVING_LOCK:
        copies = _SERVING.setdefault(model, {})
        if bf16 not in copies:
            twin = copy.deepcopy(model).eval()
            if bf16:
                for module in twin.modules():
                    if isinstance(module, torch.nn.Conv2d):
                        module.to(torch.bfloat16)
                    for name, child in module.named_children():
                        if isinstance(child, torch.nn.Linear):
                            setattr(module, name, Bf16Linear(child))
            twin.requires_grad_(False)
            twin.freeze_first_conv()
            copies[bf16] = twin
            _SERVING_COPIES.add(twin)
            _PACKED[twin] = packed_weights(twin)
        return copies[bf16]


def _packed_weights(net: DecisionTransformer) -> tuple[torch.Tensor, ...]:
    """A serving copy's oneDNN-packed weights: extra inputs of its traced graphs (:func:`_through_trace`)."""
    return _PACKED.get(net, ())


def _last_step(net: DecisionTransformer, rtg, actions, timesteps, states) -> torch.Tensor:
    """A serving pass: the last step's logits of a context given as state embeddings."""
    return net(rtg, None, actions, timesteps, inference=True, states=states, last_step_only=True)


def _encode(net: DecisionTransformer, frames) -> torch.Tensor:
    """A serving pass: frames (b, 1, 3, 72, 128) uint8 -> state embeddings (b, 1, C)."""
    return net.encode_states(frames)


class _Pass(torch.nn.Module):
    """A serving pass of ``net`` as a module, for the tracer: its inputs are the pass's, then the copy's
    packed weights, which the Linears use as their own attributes (the same tensors: the tracer
    records them as these inputs)."""

    def __init__(self, net: DecisionTransformer, run):
        super().__init__()
        self.net, self.run = net, run

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        return self.run(self.net, *args[: len(args) - len(_packed_weights(self.net))])


@dataclasses.dataclass
class _Trace:
    graph: "torch.jit.ScriptModule | None"  # None: tracing failed
    exact: dict[int, bool]  # batch size -> whether the graph gave exactly the eager answer at it


_TRACED: "weakref.WeakKeyDictionary[DecisionTransformer, dict[Callable, _Trace]]" = weakref.WeakKeyDictionary()


def _through_trace(net: DecisionTransformer, pass_: Callable, args: tuple) -> torch.Tensor:
    """``pass_(net, *args)`` for a serving copy, through a graph of the pass traced once (per copy
    and pass), at each batch size only once it has given exactly the eager answer there.

    A traced graph runs its ops without holding the GIL, so two batches run side by side on two
    cores (the eager passes spend about half their time in Python, under the GIL: two threads got
    1.06x one thread's steps, traced 2.0x), and it skips the modules' Python calls. The passes have
    no branch on values, so a graph that gives the eager answer bit for bit once at a batch size
    gives it at every input of that size: the first call at each size runs both and compares;
    a size where they differ (or a shape the trace fixed) stays eager. The copy's packed Linear
    weights go in as the graph's last inputs (:func:`_packed_weights`)."""
    B = args[-1].shape[0]
    trace = _TRACED.get(net, {}).get(pass_)
    if trace is None or B not in trace.exact:
        with _SERVING_LOCK:
            traces = _TRACED.setdefault(net, {})
            if pass_ not in traces:
                with warnings.catch_warnings():  # the tracer's notes on shapes read as Python ints: checked per batch size
                    warnings.simplefilter("ignore")
                    try:
                        graph = torch.jit.trace(_Pass(net, pass_), (*args, *_packed_weights(net)), check_trace=False)
                    except RuntimeError:
                        graph = None
                traces[pass_] = _Trace(graph, {})
            trace = traces[pass_]
            if B not in trace.exact:
                want = pass_(net, *args)
                try:
                    trace.exact[B] = trace.graph is not None and torch.equal(trace.graph(*args, *_packed_weights(net)), want)
                except RuntimeError:  # a shape the trace fixed
                    trace.exact[B] = False
                return want
    return trace.graph(*args, *_packed_weights(net)) if trace.exact[B] else pass_(net, *args)


def last_step_logits(net: DecisionTransformer, rtg: torch.Tensor, actions: torch.Tensor, timesteps: torch.Tensor,
                     states: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``net(rtg, None, actions, timesteps, mask, inference=True, states=states, last_step_only=True)``: (b, 1,
    heads); for a serving copy (:func:`serving_model`) at the full context (every step of an episode past
    its first ``context_len``) of dt-atari windows, through its traced graph (:func:`_through_trace`)."""
    args = (rtg, actions, timesteps, states)
    if mask is not None or timesteps.shape[1] != 1:  # episode windows: the traced graph is the dt-atari pass's
        return net(rtg, None, actions, timesteps, mask, inference=True, states=states, last_step_only=True)
    if states.shape[1] != net.cfg.context_len or net not in _SERVING_COPIES:
        return _last_step(net, *args)
    return _through_trace(net, _last_step, args)


def encode_frames(net: DecisionTransformer, frames: torch.Tensor) -> torch.Tensor:
    """``net.encode_states(frames)`` for one new frame per row, (b, 1, 3, 72, 128) uint8 -> (b, 1, C);
    for a serving copy, through its traced graph (:func:`_through_trace`)."""
    if frames.shape[1] != 1 or net not in _SERVING_COPIES:
        return _encode(net, frames)
    return _through_trace(net, _encode, (frames,))


def _rows_by_length(lengths: Sequence[int]) -> dict[int, list[int]]:
    """Row indices grouped by context length (first appearance order): one forward pass per length."""
    rows: dict[int, list[int]] = {}
    for j, n in enumerate(lengths):
        rows.setdefault(n, []).append(j)
    return rows


class ContextWindow:
    """One environment's context: the last ``K`` steps' state embeddings, actions, returns-to-go and
    timesteps, in buffers of ``2K`` rows, so the window is always one contiguous slice of each.

    A step writes one row; when the rows run out, the last ``K - 1`` move to the front (once every
    ``K + 1`` steps). A forward pass then reads views of the window, where stacking ``K`` separate
    rows had cost ~0.1 ms of a one-session step (measured in the server's step)."""

    def __init__(self, K: int):
        self.K = K
        self.end = 0  # rows [end - len, end) are the window
        self.states: torch.Tensor | None = None  # (2K, C), allocated at the first step in the embeddings' dtype and device
        # numpy arrays, written a row per step (a numpy store costs a fraction of a torch one); the passes read
        # them as tensors sharing their memory
        self._actions = np.zeros((2 * K, len(ACTION_NVEC)), np.int64)  # the last step's: a placeholder, then the choice
        self._rtg = np.zeros(2 * K, np.float32)
        self._timesteps = np.zeros(2 * K, np.int64)
        self.actions, self.rtg, self.timesteps = (torch.from_numpy(a) for a in (self._actions, self._rtg, self._timesteps))

    @property
    def len(self) -> int:
        """Steps in the window: every step so far, up to K (once the rows have moved, ``end`` is at least K)."""
        return min(self.end, self.K)

    def clear(self) -> None:
        self.end = 0

    def push(self, embedded: torch.Tensor, rtg: float, timestep: int) -> None:
        """Open the step being chosen: its state embedding (C,), return-to-go and timestep, and a placeholder action."""
        if self.states is None:
            self.states = torch.empty(2 * self.K, embedded.shape[-1], dtype=embedded.dtype, device=embedded.device)
        assert self.states.dtype == embedded.dtype, f"embeddings of one context in one dtype, got {embedded.dtype} after {self.states.dtype}"
        if self.end == 2 * self.K:
            keep = slice(self.end - self.K + 1, self.end)
            for buf in (self.states, self.actions, self.rtg, self.timesteps):
                buf[: self.K - 1] = buf[keep].clone()
            self.end = self.K - 1
        j = self.end
        self.states[j] = embedded
        self._actions[j] = 0
        self._rtg[j] = rtg
        self._timesteps[j] = timestep
        self.end += 1

    def window(self) -> slice:
        return slice(self.end - self.len, self.end)

    def choose(self, action: np.ndarray) -> None:
        """The action chosen for the step being chosen."""
        self._actions[self.end - 1] = action


def _stacked_contexts(windows: Sequence[ContextWindow], padded: bool = False):
    """Context windows of one length -> the forward pass's inputs: returns-to-go (b, L, 1), state
    embeddings (b, L, C), actions (b, L, 4), the first timesteps (b, 1) and no mask; one window's are
    views. ``padded`` (a model trained on episode windows): each left-padded to K, with every step's
    timestep (b, K) and the mask (b, K), False on the padding."""
    if len(windows) > 1:
        parts = zip(*(_stacked_contexts([c], padded) for c in windows))
        return tuple(None if part[0] is None else torch.cat(part) for part in parts)
    c = windows[0]
    w = c.window()
    rtg, states, actions = c.rtg[w][None, :, None], c.states[w][None], c.actions[w][None]
    if not padded:
        return rtg, states, actions, c.timesteps[w.start:w.start + 1][None], None
    pad = c.K - c.len
    return (*(_left_padded(x, pad) for x in (rtg, states, actions, c.timesteps[w][None])),
            (torch.arange(c.K) >= pad)[None])


def _left_padded(x: torch.Tensor, pad: int) -> torch.Tensor:
    """(b, L, ...) -> (b, pad + L, ...), zeros before."""
    return torch.cat([x.new_zeros((x.shape[0], pad, *x.shape[2:])), x], dim=1) if pad else x


def _padded(model: DecisionTransformer) -> bool:
    """Whether ``model``'s contexts are shown left-padded with per-step timesteps (episode windows)."""
    return model.windows == "episode"


class DecisionTransformerPolicy:
    def __init__(self, model: DecisionTransformer, num_envs: int, target_return: float, *, greedy: bool = False,
                 seed: int = 0, policy_id: str = "decision-transformer", device: str = "cpu"):
        self.model = model.eval()
        self.policy_id = policy_id
        self.target = float(target_return)
        self.greedy = greedy
        self.device = torch.device(device)
        self.generator = torch.Generator().manual_seed(seed)
        self._contexts = [ContextWindow(model.cfg.context_len) for _ in range(num_envs)]
        self._return_to_go = np.full(num_envs, self.target)
        self._step = np.zeros(num_envs, np.int64)

    def reset(self, env_index: int) -> None:
        self._contexts[env_index].clear()
        self._return_to_go[env_index] = self.target
        self._step[env_index] = 0

    def observe(self, env_index: int, reward: float) -> None:
        self._return_to_go[env_index] -= reward

    def _push(self, env_index: int, embedded: torch.Tensor) -> None:
        """Open the step being chosen: its state embedding, return-to-go and timestep, and a placeholder action."""
        self._contexts[env_index].push(embedded, self._return_to_go[env_index], self._step[env_index])

    @torch.inference_mode()
    def act(self, obs: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        out = np.zeros((len(env_indices), 4), np.int64)
        embedded = self.model.encode_states(torch.from_numpy(np.ascontiguousarray(obs))[:, None].to(self.device))[:, 0]  # (n, C)
        for j, i in enumerate(env_indices.tolist()):
            self._push(i, embedded[j])
        for rows in _rows_by_length([self._contexts[i].len for i in env_indices.tolist()]).values():
            envs = [int(env_indices[j]) for j in rows]
            rtg, states, a, t, mask = _stacked_contexts([self._contexts[i] for i in envs], _padded(self.model))
            logits = self.model(rtg.to(self.device), None, a.to(self.device), t.to(self.device), inference=True, states=states,
                                mask=None if mask is None else mask.to(self.device))
            chosen, _ = choose_actions(self.model.heads, logits[:, -1].float().cpu(), self.greedy, self.generator,
                                       probabilities=False)  # (b, 4)
            for row, i, action in zip(rows, envs, chosen.numpy()):
                out[row] = action
                self._contexts[i].choose(action)
        for i in env_indices.tolist():
            self._step[i] += 1
        return out


@torch.inference_mode()
def act_together(players: Sequence[DecisionTransformerPolicy], obs: np.ndarray, *, bf16: bool = False) -> np.ndarray:
    """One step of several one-environment players of one model (the server's concurrent sessions):
    obs (b, 3, 72, 128), row j for ``players[j]`` -> actions (b, 4). One CNN pass over all frames, one
    transformer pass per context length; each player chooses with its own generator and greediness,
    so its action is the one it gets stepped alone with the same inputs (tested)."""
    model = players[0].model
    assert all(p.model is model and len(p._contexts) == 1 for p in players), "players of one model, one environment each"
    net = serving_model(model, bf16)
    # (b, C), in the dtype the forward pass over whole frames makes (bf16 in the serving copy), so a session
    # step and a /v1/act on the same context compute alike
    embedded = encode_frames(net, torch.from_numpy(np.ascontiguousarray(obs))[:, None])[:, 0]
    for p, e in zip(players, embedded):
        p._push(0, e)
    out = np.zeros((len(players), 4), np.int64)
    for rows in _rows_by_length([p._contexts[0].len for p in players]).values():
        group = [players[j] for j in rows]
        rtg, states, a, t, mask = _stacked_contexts([p._contexts[0] for p in group], _padded(model))
        logits = last_step_logits(net, rtg, a, t, states, mask)[:, -1].float()  # (b, sum of head sizes)
        # the greedy players' argmaxes in one call (a row's argmax is its own); each other player draws alone
        greedy = choose_actions(model.heads, logits, True, probabilities=False)[0].numpy() if any(p.greedy for p in group) else None
        for row, (j, p) in enumerate(zip(rows, group)):
            out[j] = greedy[row] if p.greedy else choose_actions(
                model.heads, logits[row:row + 1], False, p.generator, probabilities=False)[0][0].numpy()  # (4,)
            p._contexts[0].choose(out[j])
    for p in players:
        p._step[0] += 1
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
        from training.train import load_model_cached

        model, cfg = load_model_cached(Path(self.run_dir) / "model.pt")
        return DecisionTransformerPolicy(model, num_envs, self.target_rtg, greedy=self.greedy, seed=self.seed * 1000 + worker,
                                         policy_id=f"dt-{cfg.model.variant}-{cfg.model.pe}")
