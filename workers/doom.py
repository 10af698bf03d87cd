"""Deadly Corridor exactly as Sample Factory 2.1.1's ``doom_deadly_corridor`` sees it: the engine.

* Sample Factory's own ``deadly_corridor.cfg`` (skill 5, death penalty 100, timeout 2100 tics,
  HUD on, buttons TURN_LEFT, TURN_RIGHT, MOVE_FORWARD, MOVE_BACKWARD, MOVE_LEFT, MOVE_RIGHT,
  ATTACK). vizdoom's bundled cfg orders the buttons differently and hides the HUD.
* Render 160x120 (CRCGCB), resize to 128x72 with nearest-neighbour, CHW uint8 (3, 72, 128).
* Frameskip 4 (``make_action(buttons, 4)``), reward x0.01, all-zero observation after the last step.
* Action Tuple(3, 3, 3, 2) = (turn, move, strafe, attack); value k > 0 presses the k-th button
  of that part, 0 presses none.

Two deliberate differences from Sample Factory, neither touching frames or rewards:

* ``reset(seed=s)`` re-seeds the engine on every call (Sample Factory only seeds the first
  episode of a process), so a seed alone fixes an episode. Without a seed, each episode's engine
  seed is drawn from the environment's own generator, so ``reset(seed=s)`` followed by plain
  resets is reproducible too.
* The episode timeout is reported as ``truncated=True`` (Sample Factory reports every end as
  terminated). ``info["outcome"]`` at the last step is ``death``, ``vest`` or ``timeout``.

This module does not import gymnasium: gymnasium imports its wrappers, and they OpenCV (~27 MB of
private memory in each rollout actor, which needs neither). ``workers.env`` is the gymnasium face
of the same class, registered as ``corridor/DeadlyCorridor-v0``.
"""

from __future__ import annotations

import importlib.resources
import signal
from pathlib import Path

import numpy as np
import vizdoom as vzd

from datasets.schema import ACTION_NVEC, OBS_SHAPE

BUTTONS = ("TURN_LEFT", "TURN_RIGHT", "MOVE_FORWARD", "MOVE_BACKWARD", "MOVE_LEFT", "MOVE_RIGHT", "ATTACK")
FRAME_SKIP = 4
REWARD_SCALE = 0.01
RENDER_RESOLUTION = vzd.ScreenResolution.RES_160X120
RENDER_MODES = ("rgb_array",)
EPISODE_TIMEOUT_TICS = 2100


def scenario_config_path() -> Path:
    """Sample Factory's own deadly_corridor.cfg (its .wad sits beside it)."""
    path = Path(str(importlib.resources.files("sf_examples.vizdoom.doom") / "scenarios" / "deadly_corridor.cfg"))
    if not path.is_file():
        raise FileNotFoundError(f"Sample Factory's scenario file is missing: {path} (is sample-factory 2.1.1 installed?)")
    return path


def action_to_buttons(action) -> list[int]:
    """(turn, move, strafe, attack) -> the 7 button states, as Sample Factory converts them."""
    buttons: list[int] = []
    for value, n in zip(action, ACTION_NVEC):
        value = int(value)
        if not 0 <= value < n:
            raise ValueError(f"sub-action {value} out of range for Discrete({n}) in action {tuple(action)}")
        part = [0] * (n - 1)
        if value > 0:
            part[value - 1] = 1
        buttons.extend(part)
    return buttons


SCREEN_SHAPE = (3, 120, 160)  # CRCGCB at RES_160X120


def _nearest_source_pixels() -> np.ndarray:
    """The flat (row * width + col) screen pixel each observation pixel copies: the pixels
    ``cv2.resize(..., INTER_NEAREST)`` picks (source index = floor(dest index * source / dest)),
    which is what Sample Factory's wrapper calls. tests/workers/test_env.py checks it against cv2."""
    (_, h, w), (_, oh, ow) = SCREEN_SHAPE, OBS_SHAPE
    rows = np.floor(np.arange(oh) * (h / oh)).astype(np.intp)
    cols = np.floor(np.arange(ow) * (w / ow)).astype(np.intp)
    return (rows[:, None] * w + cols).ravel()


_SOURCE_PIXELS = _nearest_source_pixels()


def preprocess_frame(screen_buffer: np.ndarray) -> np.ndarray:
    """(3, 120, 160) CRCGCB screen -> (3, 72, 128) uint8, nearest-neighbour like Sample Factory.

    One gather of precomputed pixels (~4x faster than cv2.resize on its HWC transpose and back,
    and the same bytes)."""
    if screen_buffer.shape != SCREEN_SHAPE:
        raise ValueError(f"screen buffer of shape {screen_buffer.shape}, expected {SCREEN_SHAPE} (CRCGCB 160x120)")
    return np.take(screen_buffer.reshape(SCREEN_SHAPE[0], -1), _SOURCE_PIXELS, axis=1).reshape(OBS_SHAPE)


class DeadlyCorridor:
    """One engine: ``reset`` and ``step`` with gymnasium's signatures and meaning (and its seeding:
    a generator seeded as gymnasium seeds an env), without gymnasium. The rollouts' actors step
    these; :class:`workers.env.DeadlyCorridorEnv` is the same class as a ``gymnasium.Env``."""

    _np_random: np.random.Generator | None = None  # the name gymnasium.Env reads for ``np_random``

    def __init__(self, render_mode: str | None = None):
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {list(RENDER_MODES)} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self._game: vzd.DoomGame | None = None
        self._last_obs = np.zeros(OBS_SHAPE, np.uint8)
        self.episode_seed: int | None = None

    def _new_game(self, seed: int) -> vzd.DoomGame:
        game = vzd.DoomGame()
        game.load_config(str(scenario_config_path()))
        game.set_screen_resolution(RENDER_RESOLUTION)
        game.set_window_visible(False)
        game.set_mode(vzd.Mode.PLAYER)
        game.set_seed(seed)
        # The engine is a child process and inherits this thread's signal mask: started with SIGINT
        # blocked, a Ctrl-C (sent to the whole process group) reaches only Python, whose handler
        # stops the rollout cleanly, instead of killing the engines under it (Ray does the same)
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            game.init()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
        buttons = tuple(str(b).split(".")[-1] for b in game.get_available_buttons())
        if buttons != BUTTONS:
            game.close()  # its engine runs already
            raise RuntimeError(f"scenario buttons {buttons} differ from the expected {BUTTONS}")
        return game

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:  # as gymnasium.utils.seeding.np_random(seed)
            if not (isinstance(seed, (int, np.integer)) and seed >= 0):
                raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
            self._np_random = np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed))))
        elif self._np_random is None:
            self._np_random = np.random.Generator(np.random.PCG64(np.random.SeedSequence()))
        doom_seed = int(seed) % 2**32 if seed is not None else int(self._np_random.integers(0, 2**32))
        if self._game is None:
            self._game = self._new_game(doom_seed)  # init() starts the first episode
        else:
            self._game.set_seed(doom_seed)
            self._game.new_episode()
        self.episode_seed = doom_seed
        self._last_obs = preprocess_frame(self._game.get_state().screen_buffer)
        return self._last_obs.copy(), {"episode_seed": doom_seed}

    def step(self, action):
        if self._game is None:
            raise RuntimeError("call reset() before step()")
        reward = self._game.make_action(action_to_buttons(action), FRAME_SKIP) * REWARD_SCALE
        info: dict = {}
        if self._game.is_episode_finished():
            obs = np.zeros(OBS_SHAPE, np.uint8)
            if self._game.is_player_dead():
                outcome = "death"
            elif self._game.get_episode_time() >= EPISODE_TIMEOUT_TICS:
                outcome = "timeout"
            else:
                outcome = "vest"
            info["outcome"] = outcome
            terminated, truncated = outcome != "timeout", outcome == "timeout"
        else:
            obs = preprocess_frame(self._game.get_state().screen_buffer)
            terminated = truncated = False
        self._last_obs = obs
        return obs.copy(), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return np.transpose(self._last_obs, (1, 2, 0)).copy()
        return None

    def close(self) -> None:
        if self._game is not None:
            self._game.close()
            self._game = None
