"""The same client tests over every simulator a server can host: the shipped nets,
``--model emulator`` (the real game as the dream) and ``--model copy`` (the last frame
again). What holds for any model holds for all three; what each promises of itself
(the emulator's dream is exact, copying never moves) is checked here too."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gats_client
from conftest import ROOT, Server, shows_ball, start_server, stop_server
from gats_client import errors

MODELS = {"nets": str(ROOT / "models" / "pong"), "emulator": "emulator", "copy": "copy"}


@pytest.fixture(scope="module", params=list(MODELS))
def model_server(request: pytest.FixtureRequest) -> Iterator[tuple[str, dict[str, Any]]]:
    kind = request.param
    s: Server = start_server("--model", MODELS[kind], namespace=f"m{kind}")
    yield kind, {"endpoint": s.endpoint, "namespace": s.namespace}
    stop_server(s)
    assert s.proc.returncode == 0, "".join(s.stderr)


def test_info_names_the_model(model_server: tuple[str, dict[str, Any]]) -> None:
    kind, kw = model_server
    info = gats_client.Connection(**kw).server_info
    assert info["env_kinds"] == ["real", "dream", "paired"]
    assert info["model"]["kind"] == kind


def test_dream_env_passes_check_env_and_is_seeded(model_server: tuple[str, dict[str, Any]]) -> None:
    _, kw = model_server
    env = gym.make("gats/DreamPong-v0", render_mode="rgb_array", horizon=30, **kw)
    check_env(env.unwrapped)
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=7)
        assert set(info) >= {"reward_probs", "p_terminal"}, "reset infos carry the model's keys"
        frames = [obs]
        for a in [2, 3, 0, 2, 2, 3, 1]:
            obs, _, term, trunc, info = env.step(a)
            frames.append(obs)
            assert np.array_equal(obs[:3], frames[-2][1:]), "older frames shift down the stack"
            if term or trunc:
                break
        runs.append(frames)
    assert all(np.array_equal(a, b) for a, b in zip(*runs, strict=True))
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (84, 84, 3)
    env.close()


def test_horizon_truncates_and_then_needs_reset(model_server: tuple[str, dict[str, Any]]) -> None:
    _, kw = model_server
    env = gats_client.DreamPongEnv(horizon=3, repeat_action_probability=0.0, **kw)
    env.reset(seed=1)
    for t in range(3):
        _, _, term, trunc, _ = env.step(0)
        assert not term and trunc == (t == 2)
    with pytest.raises(errors.NeedsReset):
        env.step(0)
    env.close()


def test_paired_follows_the_real_env(model_server: tuple[str, dict[str, Any]]) -> None:
    kind, kw = model_server
    opts: dict[str, Any] = {"repeat_action_probability": 0.0}
    paired = gats_client.PairedPongEnv(**opts, **kw)
    real = gats_client.RealPongEnv(**opts, **kw)
    p_obs, _ = paired.reset(seed=5)
    r_obs, _ = real.reset(seed=5)
    assert np.array_equal(p_obs, r_obs)
    synced = p_obs[-1]
    for t in range(60):
        a = [2, 3, 0][t // 8 % 3]
        p_obs, p_r, *_, info = paired.step(a)
        r_obs, r_r, *_ = real.step(a)
        assert np.array_equal(p_obs, r_obs) and p_r == r_r
        dream = info["dream_obs"]
        if kind == "emulator":
            assert np.array_equal(dream, p_obs), f"the emulator's dream left the game at step {t}"
            assert info["l1"] == 0.0 and info["ball_px"] in (None, 0.0)
        if kind == "copy":
            assert np.array_equal(dream[-1], synced), "copying never moves"
            assert info["ball_px"] == info["copy_ball_px"]
    paired.close()
    real.close()


def test_vector_dream_env_and_plans(model_server: tuple[str, dict[str, Any]]) -> None:
    kind, kw = model_server
    envs = gym.make_vec("gats/DreamPong-v0", num_envs=3, horizon=4, **kw)
    envs.reset(seed=3)
    for _ in range(6):  # past the horizon: the next-step autoreset mixes resets and steps
        obs, rewards, _, _, infos = envs.step(envs.action_space.sample())
        assert obs.shape == (3, 4, 84, 84) and rewards.shape == (3,)
        assert infos["reward_probs"].shape == (3, 3)
    envs.close()
    env = gats_client.RealPongEnv(**kw)
    obs, _ = env.reset(seed=2)
    p = env.plan(depth=1)
    assert len(p["values"]) == 6 and p["leaves"] == 3 and p["expanded"] == [0, 2, 3]
    assert len(env.plan(depth=1, actions="all")["values"]) == 6
    if kind == "emulator":
        with pytest.raises(errors.InvalidArgument, match="env_id"):
            env.conn.plan(obs, depth=1)
    else:
        # A session knows how long the ball has been gone (the serve clock reads it);
        # frames alone know it only where one of them shows the ball. Once the ball is
        # in play, a plan from the observation is the session's plan.
        for _ in range(60):
            if shows_ball(obs[-1]):
                break
            obs, *_ = env.step(0)
        assert shows_ball(obs[-1]), "no serve within 60 steps"
        assert env.conn.plan(obs, depth=1)["values"] == env.plan(depth=1)["values"]
    env.close()
