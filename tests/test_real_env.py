"""gats/RealPong-v0 through a real server: Gymnasium's checker, whole episodes, vector env."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gats_client
from gats_client import errors


def test_check_env_passes(env_kwargs: dict[str, Any]) -> None:
    env = gym.make("gats/RealPong-v0", render_mode="rgb_array", **env_kwargs)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_spaces_match_ale_pong_v5(env_kwargs: dict[str, Any]) -> None:
    env = gym.make("gats/RealPong-v0", **env_kwargs)
    assert env.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    assert env.action_space == gym.spaces.Discrete(6)
    assert isinstance(env.unwrapped, gats_client.RealPongEnv)
    assert env.unwrapped.get_action_meanings() == ["NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
    full = gym.make("gats/RealPong-v0", full_action_space=True, **env_kwargs)
    assert full.action_space == gym.spaces.Discrete(18)
    env.close()
    full.close()


def test_plays_a_full_episode_to_21(env_kwargs: dict[str, Any]) -> None:
    env = gym.make("gats/RealPong-v0", render_mode="rgb_array", **env_kwargs)
    obs, info = env.reset(seed=5)
    assert obs.shape == (4, 84, 84) and info["elapsed_steps"] == 0
    rng = np.random.default_rng(0)
    total, steps, terminated, truncated = 0.0, 0, False, False
    points = {1.0: 0, -1.0: 0}
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(6)))
        total += float(reward)
        if reward:
            points[float(reward)] += 1
        steps += 1
    # Pong ends when one side reaches 21 points.
    assert terminated and not truncated
    assert max(points.values()) == 21
    assert total == points[1.0] - points[-1.0] == info["episode_return"]
    assert info["elapsed_steps"] == steps
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (210, 160, 3) and frame.dtype == np.uint8
    with pytest.raises(errors.NeedsReset):
        env.step(0)
    env.close()


def test_max_episode_steps_truncates(env_kwargs: dict[str, Any]) -> None:
    env = gats_client.RealPongEnv(max_episode_steps=5, **env_kwargs)
    env.reset(seed=1)
    flags = [env.step(0)[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]
    env.close()


def test_vector_env_steps_and_autoresets_next_step(env_kwargs: dict[str, Any]) -> None:
    venv = gym.make_vec("gats/RealPong-v0", num_envs=3, max_episode_steps=4, noop_max=0, **env_kwargs)
    assert isinstance(venv.unwrapped, gats_client.RealPongVectorEnv)
    obs, _ = venv.reset(seed=10)
    assert obs.shape == (3, 4, 84, 84)
    single = gats_client.RealPongEnv(max_episode_steps=4, noop_max=0, **env_kwargs)
    single_obs, _ = single.reset(seed=11)
    # Sub-env 1 was seeded with 10 + 1: the same start as a single env seeded 11.
    np.testing.assert_array_equal(obs[1], single_obs)
    actions = np.array([0, 2, 3])
    for t in range(4):
        obs, rewards, terminated, truncated, infos = venv.step(actions)
        assert rewards.shape == (3,)
        assert list(truncated) == [t == 3] * 3
        assert list(infos["elapsed_steps"]) == [t + 1] * 3
    # NEXT_STEP autoreset: this step resets every sub-env, reward 0, flags false.
    obs, rewards, terminated, truncated, infos = venv.step(actions)
    assert not truncated.any() and not terminated.any() and not rewards.any()
    assert list(infos["elapsed_steps"]) == [0, 0, 0]
    venv.close()
    single.close()


def test_vector_env_stacks_newest_frames_into_the_observations_of_whole_stacks(
    env_kwargs: dict[str, Any],
) -> None:
    # Sticky actions on and a short episode: the steps and the autoresets of both agree.
    kw: dict[str, Any] = {"max_episode_steps": 6, **env_kwargs}
    newest = gats_client.RealPongVectorEnv(num_envs=3, **kw)
    plain = gats_client.RealPongVectorEnv(num_envs=3, newest_frame=False, **kw)
    shapes: dict[str, list[int]] = {"newest": [], "plain": []}
    Batch = Callable[..., list[dict[str, Any]]]

    def spy(batch: Batch, seen: list[int]) -> Batch:
        """``batch``, noting how many frames each result's observation holds."""

        def spied(ops: list[dict[str, Any]], newest_frame: bool = False) -> list[dict[str, Any]]:
            results = batch(ops, newest_frame)
            seen.extend(int(r["ok"]["obs"]["shape"][0]) for r in results)
            return results

        return spied

    newest.conn.batch = spy(newest.conn.batch, shapes["newest"])  # type: ignore[method-assign]
    plain.conn.batch = spy(plain.conn.batch, shapes["plain"])  # type: ignore[method-assign]
    a, _ = newest.reset(seed=3)
    b, _ = plain.reset(seed=3)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(1)
    for t in range(16):
        actions = rng.integers(0, 6, 3)
        a, ra, ta, ua, _ = newest.step(actions)
        b, rb, tb, ub, _ = plain.step(actions)
        np.testing.assert_array_equal(a, b, err_msg=f"step {t}")
        assert (ra == rb).all() and (ta == tb).all() and (ua == ub).all()
        a[:] = 0  # the caller's copy: writing to it leaves the next stacks alone
    # Steps came back as newest frames, resets (the first and the autoresets) as stacks.
    assert shapes["newest"].count(1) == 3 * 14 and shapes["newest"].count(4) == 3 * 3
    assert set(shapes["plain"]) == {4}
    newest.close()
    plain.close()


def test_make_with_module_prefix_registers(env_kwargs: dict[str, Any]) -> None:
    env = gym.make("gats_client:gats/RealPong-v0", **env_kwargs)
    assert env.spec is not None and env.spec.id == "gats/RealPong-v0"
    env.close()
