"""The environment as gymnasium sees it: :class:`DeadlyCorridorEnv`, registered as
``corridor/DeadlyCorridor-v0`` (Sample Factory trains on it, Minari exports name it), and what a
dataset's manifest records of it. The engine and its conventions (frames, buttons, seeding,
outcomes) are :mod:`workers.doom`'s.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np

from datasets.schema import ACTION_NVEC, OBS_SHAPE
from workers.doom import BUTTONS, FRAME_SKIP, RENDER_MODES, REWARD_SCALE, DeadlyCorridor

ENV_ID = "corridor/DeadlyCorridor-v0"
SF_ENV_NAME = "doom_deadly_corridor"


class DeadlyCorridorEnv(DeadlyCorridor, gym.Env):
    """:class:`workers.doom.DeadlyCorridor` with its spaces, as a ``gymnasium.Env``."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 35 // FRAME_SKIP}

    def __init__(self, render_mode: str | None = None):
        super().__init__(render_mode)
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, dtype=np.uint8)
        self.action_space = gym.spaces.Tuple([gym.spaces.Discrete(n) for n in ACTION_NVEC])


def versions() -> dict[str, str]:
    """Versions recorded in dataset manifests."""
    from importlib.metadata import version

    return {name: version(name) for name in ("vizdoom", "sample-factory", "corridor", "gymnasium")}


def env_manifest() -> dict:
    return {
        "id": ENV_ID,
        "sample_factory_env": SF_ENV_NAME,
        "versions": versions(),
        "frame_skip": FRAME_SKIP,
        "reward_scale": REWARD_SCALE,
        "obs_shape": list(OBS_SHAPE),
        "action_nvec": list(ACTION_NVEC),
        "buttons": list(BUTTONS),
    }


def gym_env_spec() -> dict:
    """gymnasium's EnvSpec of the environment, as a JSON object (Minari's ``env_spec``)."""
    return json.loads(gym.spec(ENV_ID).to_json())


if ENV_ID not in gym.registry:  # the entry point normally registers it on `import gymnasium`
    gym.register(id=ENV_ID, entry_point="workers.env:DeadlyCorridorEnv")
