"""Parity: the server's real Pong against ale-py + Gymnasium's own wrappers.

Same ROM, seed and action sequence over whole episodes. With sticky actions 0.0 and
noop_max 0 the two RNG streams play no part, and observations, rewards and flags must be
bit-identical. (With sticky actions or noop starts, each side draws from its own RNG:
gats from a seeded PCG64 in Rust, ale-py from ALE's and NumPy's, so frames differ.)
"""

from __future__ import annotations

from typing import Any

import ale_py
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

import gats_client

gym.register_envs(ale_py)


def reference(full_action_space: bool, frameskip: int) -> gym.Env[np.ndarray, int]:
    base = gym.make(
        "ALE/Pong-v5",
        frameskip=1,
        repeat_action_probability=0.0,
        full_action_space=full_action_space,
    )
    env = AtariPreprocessing(base, noop_max=0, frame_skip=frameskip, screen_size=84)
    return FrameStackObservation(env, 4)


@pytest.mark.parametrize(
    ("seed", "full_action_space", "frameskip", "episodes"),
    [(0, False, 4, 2), (7, True, 3, 1)],
)
def test_whole_episodes_match_gymnasium_bit_for_bit(
    env_kwargs: dict[str, Any], seed: int, full_action_space: bool, frameskip: int, episodes: int
) -> None:
    ref = reference(full_action_space, frameskip)
    ours = gats_client.RealPongEnv(
        repeat_action_probability=0.0,
        noop_max=0,
        frameskip=frameskip,
        full_action_space=full_action_space,
        **env_kwargs,
    )
    assert ours.action_space == ref.action_space
    rng = np.random.default_rng(seed)
    for episode in range(episodes):
        s = seed + episode if episode == 0 else None  # later episodes continue the stream
        ref_obs, _ = ref.reset(seed=s)
        obs, _ = ours.reset(seed=s)
        np.testing.assert_array_equal(obs, ref_obs, err_msg=f"reset of episode {episode}")
        steps = 0
        while True:
            # Runs of one action, as agents produce, so that the paddle really moves.
            assert isinstance(ref.action_space, gym.spaces.Discrete)
            a = int(rng.integers(ref.action_space.n))
            for _ in range(int(rng.integers(1, 8))):
                ref_obs, ref_r, ref_term, ref_trunc, _ = ref.step(a)
                obs, r, term, trunc, _ = ours.step(a)
                steps += 1
                assert (r, term, trunc) == (ref_r, ref_term, ref_trunc), f"step {steps}"
                if not np.array_equal(obs, ref_obs):
                    diff = np.argwhere(obs != ref_obs)
                    pytest.fail(f"episode {episode} step {steps}: {len(diff)} pixels differ, first {diff[0]}")
                if term or trunc:
                    break
            if term or trunc:
                break
        assert term, "Pong episodes end by the score, not a limit"
        assert steps > 500
    ours.close()
    ref.close()
