"""The environment is Sample Factory's doom_deadly_corridor, pixel for pixel."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from workers.env import BUTTONS, ENV_ID, DeadlyCorridorEnv, action_to_buttons


def _rollout(env, seed: int, actions) -> tuple[list[np.ndarray], list[float]]:
    obs, _ = env.reset(seed=seed)
    frames, rewards = [np.asarray(obs)], []
    for a in actions:
        obs, r, terminated, truncated, _ = env.step(a)
        frames.append(np.asarray(obs))
        rewards.append(r)
        if terminated or truncated:
            break
    return frames, rewards


def _actions(n: int, seed: int) -> list[tuple[int, ...]]:
    rng = np.random.default_rng(seed)
    return [tuple(int(x) for x in rng.integers(0, (3, 3, 3, 2))) for _ in range(n)]


def test_registered_and_passes_gymnasium_checker():
    env = gym.make(ENV_ID)
    assert env.observation_space.shape == (3, 72, 128) and env.observation_space.dtype == np.uint8
    assert env.action_space == gym.spaces.Tuple([gym.spaces.Discrete(n) for n in (3, 3, 3, 2)])
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_button_mapping():
    assert BUTTONS == ("TURN_LEFT", "TURN_RIGHT", "MOVE_FORWARD", "MOVE_BACKWARD", "MOVE_LEFT", "MOVE_RIGHT", "ATTACK")
    assert action_to_buttons((0, 0, 0, 0)) == [0] * 7
    assert action_to_buttons((1, 2, 0, 1)) == [1, 0, 0, 1, 0, 0, 1]
    assert action_to_buttons((2, 1, 2, 0)) == [0, 1, 1, 0, 0, 1, 0]
    with pytest.raises(ValueError, match="out of range"):
        action_to_buttons((3, 0, 0, 0))


def test_same_seed_same_episode_even_on_a_used_env():
    actions = _actions(200, seed=1)
    env = DeadlyCorridorEnv()
    f1, r1 = _rollout(env, 11, actions)
    _rollout(env, 12, actions)  # something else in between
    f2, r2 = _rollout(env, 11, actions)
    env.close()
    fresh = DeadlyCorridorEnv()
    f3, r3 = _rollout(fresh, 11, actions)
    fresh.close()
    assert len(f1) > 20
    assert r1 == r2 == r3
    assert all(np.array_equal(a, b) and np.array_equal(a, c) for a, b, c in zip(f1, f2, f3))
    # and a different seed gives a different episode
    other = DeadlyCorridorEnv()
    f4, r4 = _rollout(other, 99, actions)
    other.close()
    assert r4 != r1 or any(not np.array_equal(a, b) for a, b in zip(f1, f4))


def _sample_factory_env():
    from sf_examples.vizdoom.doom.doom_utils import doom_env_by_name, make_doom_env_from_spec
    from sf_examples.vizdoom.train_vizdoom import parse_vizdoom_cfg

    cfg = parse_vizdoom_cfg(argv=["--env=doom_deadly_corridor", "--experiment=corridor_test"])
    return make_doom_env_from_spec(doom_env_by_name("doom_deadly_corridor"), "doom_deadly_corridor", cfg, None)


@pytest.mark.parametrize("seed", [0, 3])  # a 34-step and a 300-step episode
def test_pixel_for_pixel_equal_to_sample_factory(seed):
    actions = _actions(300, seed=seed)
    sf_env = _sample_factory_env()
    sf_frames, sf_rewards = _rollout(sf_env, seed, actions)
    sf_env.close()
    env = DeadlyCorridorEnv()
    frames, rewards = _rollout(env, seed, actions)
    env.close()
    assert len(frames) == len(sf_frames) > 20
    for t, (a, b) in enumerate(zip(frames, sf_frames)):
        assert a.shape == b.shape == (3, 72, 128), t
        assert np.array_equal(a, b), f"frame {t} differs in {(a != b).sum()} values"
    assert rewards == pytest.approx(sf_rewards, abs=1e-9)
    assert any(r != 0 for r in rewards)


def test_episode_end_outcome_and_flags():
    env = DeadlyCorridorEnv()
    env.reset(seed=3)
    terminated = truncated = False
    info = {}
    n = 0
    while not (terminated or truncated):  # standing still: the enemies kill the player, or time runs out
        obs, r, terminated, truncated, info = env.step((0, 0, 0, 0))
        n += 1
    env.close()
    assert info["outcome"] in ("death", "timeout")
    assert truncated == (info["outcome"] == "timeout") and terminated == (info["outcome"] == "death")
    assert not obs.any(), "Sample Factory returns an all-zero frame after the last step"
    assert n <= 525
