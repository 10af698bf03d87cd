"""The environment is Sample Factory's doom_deadly_corridor, pixel for pixel."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from workers.doom import BUTTONS, action_to_buttons
from workers.env import ENV_ID, DeadlyCorridorEnv


def _rollout(env, seed: int, actions) -> tuple[list[np.ndarray], list[float], list[tuple[bool, bool]]]:
    """Frames, rewards and (terminated, truncated) of each step, until the episode ends."""
    obs, _ = env.reset(seed=seed)
    frames, rewards, flags = [np.asarray(obs)], [], []
    for a in actions:
        obs, r, terminated, truncated, _ = env.step(a)
        frames.append(np.asarray(obs))
        rewards.append(r)
        flags.append((bool(terminated), bool(truncated)))
        if terminated or truncated:
            break
    return frames, rewards, flags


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
    f1, r1, _ = _rollout(env, 11, actions)
    _rollout(env, 12, actions)  # something else in between
    f2, r2, _ = _rollout(env, 11, actions)
    env.close()
    fresh = DeadlyCorridorEnv()
    f3, r3, _ = _rollout(fresh, 11, actions)
    fresh.close()
    assert len(f1) > 20
    assert r1 == r2 == r3
    assert all(np.array_equal(a, b) and np.array_equal(a, c) for a, b, c in zip(f1, f2, f3))
    # and a different seed gives a different episode
    other = DeadlyCorridorEnv()
    f4, r4, _ = _rollout(other, 99, actions)
    other.close()
    assert r4 != r1 or any(not np.array_equal(a, b) for a, b in zip(f1, f4))


def _sample_factory_env():
    from sf_examples.vizdoom.doom.doom_utils import doom_env_by_name, make_doom_env_from_spec
    from sf_examples.vizdoom.train_vizdoom import parse_vizdoom_cfg

    cfg = parse_vizdoom_cfg(argv=["--env=doom_deadly_corridor", "--experiment=corridor_test"])
    return make_doom_env_from_spec(doom_env_by_name("doom_deadly_corridor"), "doom_deadly_corridor", cfg, None)


def _expert_actions(seed: int) -> list[tuple[int, ...]]:
    """The committed expert's greedy actions in one episode that reaches the vest."""
    from workers.appo_policy import BatchedAppoPolicy
    from workers.policy_knobs import ActionMixing
    from workers.policy_registry import PolicyRegistry

    net, _ = PolicyRegistry().load_net("deadly-corridor-appo")
    policy = BatchedAppoPolicy(net, 1, ActionMixing(greedy=True), seed=0, policy_id="expert")
    env = DeadlyCorridorEnv()
    obs, _ = env.reset(seed=seed)
    policy.reset(0)
    actions, info, done = [], {}, False
    while not done:
        a = tuple(int(x) for x in policy.act(np.asarray(obs)[None], np.array([0]))[0])
        obs, r, terminated, truncated, info = env.step(a)
        policy.observe(0, r)
        actions.append(a)
        done = terminated or truncated
    env.close()
    assert info["outcome"] == "vest", info
    return actions


# Every way an episode ends: random play killed after 34 steps (seed 0), random play surviving to
# the 525-step timeout (seed 4), and the expert reaching the vest.
@pytest.mark.parametrize("seed,ending", [(0, "death"), (4, "timeout"), (1, "vest")])
def test_pixel_for_pixel_equal_to_sample_factory(seed, ending):
    actions = _expert_actions(seed) if ending == "vest" else _actions(600, seed=seed)
    sf_env = _sample_factory_env()
    sf_frames, sf_rewards, sf_flags = _rollout(sf_env, seed, actions)
    sf_env.close()
    env = DeadlyCorridorEnv()
    frames, rewards, flags = _rollout(env, seed, actions)
    env.close()
    assert len(frames) == len(sf_frames) > 20
    for t, (a, b) in enumerate(zip(frames, sf_frames)):
        assert a.shape == b.shape == (3, 72, 128), t
        assert np.array_equal(a, b), f"frame {t} differs in {(a != b).sum()} values"
    assert rewards == pytest.approx(sf_rewards, abs=1e-9)
    assert any(r != 0 for r in rewards)
    # terminated/truncated at every step: the same, but for the one documented difference: Sample
    # Factory reports every end as terminated, we report the timeout as truncated (gymnasium's meaning)
    assert flags[:-1] == sf_flags[:-1] and not any(any(f) for f in flags[:-1])
    assert sf_flags[-1] == (True, False)
    expected_end = {"death": (True, False), "vest": (True, False), "timeout": (False, True)}[ending]
    assert flags[-1] == expected_end
    if ending == "timeout":
        assert len(rewards) == 525
    if ending == "vest":
        assert sum(rewards) > 10  # the vest's +1000 (x0.01) dominates


def test_the_frame_gather_picks_the_pixels_cv2_nearest_resize_picks():
    """preprocess_frame gathers precomputed pixels; on screens where every pixel differs from its
    neighbours, it must give cv2.resize(INTER_NEAREST)'s bytes (what Sample Factory's wrapper calls)."""
    import cv2

    from workers.doom import SCREEN_SHAPE, preprocess_frame

    rng = np.random.default_rng(0)
    for _ in range(5):
        screen = rng.integers(0, 256, SCREEN_SHAPE, dtype=np.uint8)
        want = cv2.resize(np.transpose(screen, (1, 2, 0)), (128, 72), interpolation=cv2.INTER_NEAREST).transpose(2, 0, 1)
        got = preprocess_frame(screen)
        assert got.shape == (3, 72, 128) and got.dtype == np.uint8 and got.flags.c_contiguous
        assert np.array_equal(got, want), f"{(got != want).sum()} values differ"
    with pytest.raises(ValueError, match=r"\(3, 120, 160\)"):
        preprocess_frame(np.zeros((3, 240, 320), np.uint8))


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
