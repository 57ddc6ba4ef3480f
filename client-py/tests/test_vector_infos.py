"""The vector envs' info layout when sub-envs report different keys (one resets while
another steps): Gymnasium's ``infos[key]`` / ``infos["_" + key]`` masks."""

from __future__ import annotations

import numpy as np

from gats_client.vector import stack_infos


def test_a_key_only_some_sub_envs_report_is_masked_not_a_key_error() -> None:
    stepped = {"lives": 0, "reward_probs": [0.1, 0.8, 0.1], "p_terminal": 0.01}
    reset = {"lives": 0}
    infos = stack_infos([stepped, reset, stepped])
    assert infos["_lives"].tolist() == [True, True, True]
    assert infos["_reward_probs"].tolist() == [True, False, True]
    assert infos["reward_probs"].shape == (3, 3)
    np.testing.assert_allclose(infos["reward_probs"][1], 0.0)
    np.testing.assert_allclose(infos["reward_probs"][2], [0.1, 0.8, 0.1])
    assert infos["_p_terminal"].tolist() == [True, False, True]


def test_none_counts_as_absent_and_a_key_no_one_has_is_left_out() -> None:
    infos = stack_infos([{"a": None, "b": 1.5}, {"a": None, "b": 2.5}])
    assert "a" not in infos and "_a" not in infos
    assert infos["b"].tolist() == [1.5, 2.5]


def test_keys_every_sub_env_reports_keep_their_types_and_mixed_ones_take_the_general_path() -> None:
    infos = stack_infos(
        [
            {"lives": 3, "episode_return": -1.0, "done": False, "mixed": 1},
            {"lives": 2, "episode_return": 2.5, "done": True, "mixed": 0.5},
        ]
    )
    assert infos["lives"].dtype == np.int64 and infos["lives"].tolist() == [3, 2]
    assert infos["episode_return"].dtype == np.float64 and infos["episode_return"].tolist() == [-1.0, 2.5]
    assert infos["done"].dtype == np.bool_ and infos["done"].tolist() == [False, True]
    # An int beside a float is stacked as numpy promotes them, as before.
    assert infos["mixed"].dtype == np.float64 and infos["mixed"].tolist() == [1.0, 0.5]
    for key in ("lives", "episode_return", "done", "mixed"):
        assert infos[f"_{key}"].dtype == np.bool_ and infos[f"_{key}"].tolist() == [True, True]
