"""Inference sessions: the server keeps each playing client's context.

A session is one ``BatchedPolicy`` with a single environment slot (for a Decision Transformer,
``DecisionTransformerPolicy``, which keeps state embeddings, so a step is one CNN pass plus one
transformer pass). A client sends one frame and the reward of its previous action per step.
Weights are loaded once per model and shared by that model's sessions. Idle sessions expire
(measured on the ``clock`` given, ``time.time`` by default).

Concurrent steps of one Decision Transformer's sessions go through one forward pass
(``services.batching.MicroBatcher``, at most ``batch_wait_s`` of waiting, none for a lone client;
``training.dt_player.act_together``), and so do concurrent ``/v1/act`` contexts of one model
(:meth:`Sessions.act`); each session still draws with its own generator, so batching changes no
action. ``bf16`` (where the CPU runs it natively) runs them in the model's bf16 serving copy
(``training.dt_player.serving_model``: what bf16 autocast computes, without its per-op cost).

A session belongs to the token that opened it (``owner``, an id of the token, never the token):
for any other owner it does not exist (NotFound, 404), so no other client can read, step or end
it. Each owner may have ``max_sessions_per_token`` open, and all of them ``max_sessions``
(``services.limits.admit_session``: Busy, 429 with Retry-After).
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import math
import struct
import threading
import time
import uuid
import weakref
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import numpy as np

from datasets.schema import OBS_SHAPE
from services.batching import CoreSlots, MicroBatcher
from services.catalog import Catalog
from services.errors import Gone, Invalid, NotFound
from services.limits import admit_session
from services.store import Store

SUB_ACTIONS = ("turn", "move", "strafe", "attack")
FRAME_BYTES = int(np.prod(OBS_SHAPE))


@dataclasses.dataclass
class Session:
    id: str
    model: str
    policy: object
    target_rtg: float | None
    created: float
    last_used: float
    owner: str | None = None
    steps: int = 0
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)


def action_json(action) -> dict:
    """An action's part of a step's reply (read only: replies of one action share it)."""
    return _action_json(tuple(map(int, action)))


@functools.lru_cache(maxsize=None)  # the action space is small (ACTION_NVEC); building it took ~12 us of a step
def _action_json(action: tuple[int, ...]) -> dict:
    from workers.doom import BUTTONS, action_to_buttons

    return {"action": dict(zip(SUB_ACTIONS, action)), "sub_actions": list(action),
            "buttons": dict(zip(BUTTONS, action_to_buttons(action)))}


def _contexts_runner(model, bf16: bool):
    def run(contexts):
        from training.dt_player import act_on_contexts

        return act_on_contexts(model, contexts, bf16=bf16)

    return run


MAX_ABS_REWARD = 1e4  # a step's reward of the previous action, either way (the step route and the stream)
STREAM_STEP_BYTES = 8 + FRAME_BYTES  # a stream message: the reward as a little-endian float64, then the frame


def encode_stream_step(frame: np.ndarray, reward: float) -> bytes:
    """One binary message of a session stream (what a client sends): the reward, then the frame."""
    return np.float64(reward).astype("<f8").tobytes() + np.ascontiguousarray(frame, np.uint8).tobytes()


def decode_stream_step(message: bytes | None) -> tuple[np.ndarray, float]:
    """One binary message of a session stream -> (frame, reward of the previous action)."""
    if message is None or len(message) != STREAM_STEP_BYTES:
        got = "a text message" if message is None else f"{len(message)} bytes"
        raise Invalid(f"a stream step is one binary message of {STREAM_STEP_BYTES} bytes: the previous action's reward "
                      f"as a little-endian float64, then the frame ({FRAME_BYTES} bytes, uint8, "
                      f"{'x'.join(map(str, OBS_SHAPE))} CHW); got {got}")
    (reward,) = struct.unpack_from("<d", message)
    if not math.isfinite(reward) or abs(reward) > MAX_ABS_REWARD:
        raise Invalid(f"reward: must be finite and within +-{MAX_ABS_REWARD:g}, got {reward!r}", field="reward")
    return decode_frame(memoryview(message)[8:]), reward


def decode_frame(data: bytes | memoryview, field: str | None = None) -> np.ndarray:
    """One observation from its raw bytes; ``field`` names it where a request holds several (``frames[3]``)."""
    if len(data) != FRAME_BYTES:
        raise Invalid(f"{field or 'frame'}: expected {FRAME_BYTES} bytes (uint8, {'x'.join(map(str, OBS_SHAPE))} CHW), got {len(data)}",
                      field=field)
    return np.frombuffer(data, np.uint8).reshape(OBS_SHAPE).copy()  # writable, as torch wants


class Sessions:
    def __init__(self, catalog: Catalog, store: Store, *, ttl_s: float, max_sessions: int, max_sessions_per_token: int | None = None,
                 clock: Callable[[], float] = time.time, bf16: bool = False, batch_wait_s: float = 0.002,
                 batch_slots: Sequence[frozenset[int]] | None = None):
        # batch_slots: the cores of each batch that may run at once (services.limits.inference_slots); None: one, anywhere
        self.bf16, self.batch_wait_s = bf16, batch_wait_s
        self.batch_slots = CoreSlots(batch_slots) if batch_slots else None
        self._batchers: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # (model, kind) -> MicroBatcher
        self._batchers_lock = threading.Lock()
        self.catalog = catalog
        self.store = store
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self.max_sessions_per_token = max_sessions_per_token or max_sessions
        self.clock = clock
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        # the threads that take the event loop's steps (a step blocks its thread while its batch runs): one per
        # session that may be open, so no step waits for a thread; cheaper to hand over than anyio's thread pool
        self._step_threads = ThreadPoolExecutor(max_workers=max_sessions, thread_name_prefix="session-step")

    def __len__(self) -> int:
        return len(self._sessions)

    def open(self, name: str, *, target_rtg: float | str | None, greedy: bool, seed: int, owner: str | None = None) -> Session:
        """A session of ``owner`` playing model ``name`` (NotFound naming the models; Busy at a limit). Weights are loaded
        once per model version and shared by its sessions (``load_model_cached`` / ``load_net_cached``)."""
        self.expire()
        source, facts = self.catalog.source(name, seed=seed, greedy=greedy, target_rtg=target_rtg)
        with self.catalog.loading(name):
            policy = source(1)
        policy.reset(0)
        target = facts.get("target_rtg")
        now = self.clock()
        session = Session(uuid.uuid4().hex[:16], name, policy, target, now, now, owner)
        with self._lock:
            admit_session(self.max_sessions, self.max_sessions_per_token, len(self._sessions),
                          sum(s.owner == owner for s in self._sessions.values()))
            self._sessions[session.id] = session
        self.store.add_session(session.id, name, target, owner)
        return session

    def get(self, session_id: str, owner: str | None = None) -> Session:
        """The open session ``session_id`` of ``owner`` (NotFound if there is none of theirs, Gone if it has ended)."""
        session = self._sessions.get(session_id)
        if session is None:
            row = self.store.session(session_id)
            if row is None or row.get("owner") != owner:
                raise NotFound(f"no session {session_id!r}")
            raise Gone(f"session {session_id!r} is {row['state']}; open a new one")
        if session.owner != owner:
            raise NotFound(f"no session {session_id!r}")
        return session

    def record(self, session_id: str, owner: str | None = None) -> dict:
        """The stored metadata of ``owner``'s session (open or ended; NotFound for anyone else's)."""
        row = self.store.session(session_id)
        if row is None or row.get("owner") != owner:
            raise NotFound(f"no session {session_id!r}")
        row.pop("owner")
        return {**row, "steps": self.steps(session_id, default=row["steps"])}

    def step(self, session_id: str, frame: np.ndarray, reward: float, owner: str | None = None) -> dict:
        session = self.get(session_id, owner)
        with session.lock:  # one step of a session at a time, so a batch never holds a session twice
            if session.steps > 0:
                session.policy.observe(0, float(reward))  # the reward of the previous action
            model = getattr(session.policy, "model", None)  # a Decision Transformer's sessions are batched
            if model is None:
                action = session.policy.act(frame[None], np.array([0]))[0]
            else:
                action = self.batcher(model, "step").submit((session.policy, frame), client=session.id)
            session.steps += 1
            session.last_used = self.clock()
            steps = session.steps
        if steps % 50 == 1:
            self.store.touch_session(session_id, steps)
        return {"session": session_id, "step": steps - 1, **action_json(action)}

    async def step_async(self, session_id: str, frame: np.ndarray, reward: float, owner: str | None = None) -> dict:
        """:meth:`step` from the event loop, on the sessions' own step threads."""
        return await asyncio.get_running_loop().run_in_executor(self._step_threads, self.step, session_id, frame, reward, owner)

    def act(self, model, context, client: str | None = None):
        """A stateless ``/v1/act`` context (``training.dt_player.Context``), batched with concurrent ones of ``model``
        (checked first: a bad context fails its own request, never the batch it would have joined)."""
        context.check(model.cfg.context_len)
        return self.batcher(model, "act").submit(context, client=client)

    def batcher(self, model, kind: str) -> MicroBatcher:
        """The batcher of ``model``'s session steps (``kind`` "step") or ``/v1/act`` contexts ("act"), made once."""
        with self._batchers_lock:
            per_model = self._batchers.setdefault(model, {})
            if kind not in per_model:
                per_model[kind] = MicroBatcher(self._run_steps if kind == "step" else _contexts_runner(model, self.bf16),
                                               max_wait_s=self.batch_wait_s, slots=self.batch_slots)
            return per_model[kind]

    def batching_counts(self) -> dict[str, int]:
        """Over all models: batches run, the requests in them, the largest batch and the requests
        waiting for the next one (for /metrics)."""
        with self._batchers_lock:
            batchers = [b for per_model in self._batchers.values() for b in per_model.values()]
        return {"batches": sum(b.batches for b in batchers), "requests": sum(b.items for b in batchers),
                "largest": max((b.largest for b in batchers), default=0), "waiting": sum(b.waiting for b in batchers)}

    def _run_steps(self, items) -> list:
        from training.dt_player import act_together

        policies = [policy for policy, _ in items]
        return list(act_together(policies, np.stack([frame for _, frame in items]), bf16=self.bf16))

    def steps(self, session_id: str, default: int) -> int:
        """Steps taken by a live session (the store has them only every 50 steps), else ``default``."""
        session = self._sessions.get(session_id)
        return session.steps if session is not None else default

    def close(self, session_id: str, state: str = "closed", owner: str | None = None) -> dict:
        session = self.get(session_id, owner)
        with self._lock:
            self._sessions.pop(session_id, None)
        self.store.touch_session(session_id, session.steps)
        self.store.end_session(session_id, state)
        return self.record(session_id, session.owner)

    def expire(self) -> int:
        now = self.clock()
        idle = [(s.id, s.owner) for s in list(self._sessions.values()) if now - s.last_used > self.ttl_s]
        for session_id, owner in idle:
            try:
                self.close(session_id, "expired", owner)
            except (NotFound, Gone):  # closed meanwhile by its client
                pass
        return len(idle)

    def close_all(self) -> None:
        for session in list(self._sessions.values()):
            try:
                self.close(session.id, "closed", session.owner)
            except (NotFound, Gone):  # closed meanwhile by its client
                pass
