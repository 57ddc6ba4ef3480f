"""Dream and paired sessions and plan queries against a server with the shipped model."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import msgpack
import numpy as np
import pytest
import zenoh
from gymnasium.utils.env_checker import check_env

import gats_client
from conftest import ROOT, Server, server_binary, shows_ball
from gats_client import errors

MODEL = ROOT / "models" / "pong"


def test_info_describes_the_model(server: Server, env_kwargs: dict[str, Any]) -> None:
    info = gats_client.Connection(**env_kwargs).server_info
    assert info["env_kinds"] == ["real", "dream", "paired"]
    model = info["model"]
    assert model["train_steps"] > 0
    assert model["ngf"] == 24
    assert model["max_plan_depth"] >= 2
    assert model["leaves"] == "q"  # gats-serve's default; --leaves q-prime for the paper's Q'
    # The model's directory by name, not where it lies on the server's disk.
    assert model["path"] == MODEL.name and model["kind"] == "nets"


def test_dream_env_passes_check_env(env_kwargs: dict[str, Any]) -> None:
    env = gym.make("gats/DreamPong-v0", render_mode="rgb_array", horizon=30, **env_kwargs)
    check_env(env.unwrapped)
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.shape == (84, 84, 3)
    env.close()


def rollout(
    env: gym.Env[Any, Any], seed: int, actions: list[int]
) -> tuple[list[np.ndarray], list[float], dict[str, Any]]:
    obs, info = env.reset(seed=seed)
    frames, rewards = [obs], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        frames.append(obs)
        rewards.append(float(r))
        if term or trunc:
            break
    return frames, rewards, info


def test_dream_is_determined_by_the_seed(env_kwargs: dict[str, Any]) -> None:
    env = gats_client.DreamPongEnv(**env_kwargs)
    actions = [2, 3, 0, 1, 4, 5] * 5
    a_frames, a_rewards, a_info = rollout(env, 11, actions)
    b_frames, b_rewards, _ = rollout(env, 11, actions)
    c_frames, _, _ = rollout(env, 12, actions)
    assert all(np.array_equal(x, y) for x, y in zip(a_frames, b_frames, strict=True))
    assert a_rewards == b_rewards
    assert not all(np.array_equal(x, y) for x, y in zip(a_frames, c_frames, strict=False))
    # The dream starts from the real reset of the same seed.
    real = gats_client.RealPongEnv(**env_kwargs)
    assert np.array_equal(real.reset(seed=11)[0], a_frames[0])
    # The newest frame changes (the model generates), older frames shift down the stack.
    assert np.array_equal(a_frames[1][:3], a_frames[0][1:])
    probs = a_info["reward_probs"]
    assert len(probs) == 3 and abs(sum(probs) - 1) < 1e-4
    assert 0.0 <= a_info["p_terminal"] <= 1.0
    env.close()
    real.close()


def test_horizon_truncates_and_then_needs_reset(env_kwargs: dict[str, Any]) -> None:
    env = gats_client.DreamPongEnv(horizon=7, **env_kwargs)
    env.reset(seed=1)
    flags = []
    for _ in range(7):
        _, _, term, trunc, info = env.step(0)
        flags.append((term, trunc))
        if term:
            pytest.skip("the model predicted the end before the horizon")
    assert flags[-1] == (False, True) and not any(t for _, t in flags[:-1])
    assert info["elapsed_steps"] == 7
    with pytest.raises(errors.NeedsReset):
        env.step(0)
    env.close()


def test_paired_env_steps_real_and_dream_together(env_kwargs: dict[str, Any]) -> None:
    opts: dict[str, Any] = {"repeat_action_probability": 0.0, "noop_max": 0}
    paired = gym.make("gats/PairedPong-v0", **opts, **env_kwargs).unwrapped
    real = gats_client.RealPongEnv(**opts, **env_kwargs)
    assert isinstance(paired, gats_client.PairedPongEnv)
    p_obs, _ = paired.reset(seed=5)
    r_obs, _ = real.reset(seed=5)
    assert np.array_equal(p_obs, r_obs)
    for t in range(40):
        a = [2, 3][t // 10 % 2]
        p_obs, p_r, p_term, _, info = paired.step(a)
        r_obs, r_r, r_term, _, _ = real.step(a)
        # Observations and rewards are the real env's: existing agents run unchanged.
        assert np.array_equal(p_obs, r_obs) and p_r == r_r and p_term == r_term
        assert info["dream_obs"].shape == (4, 84, 84)
        assert info["steps_since_sync"] == t + 1
        # The pixel figures are those of the newest real and dream frames.
        diff = np.abs(p_obs[-1].astype(np.float64) - info["dream_obs"][-1].astype(np.float64)) / 255.0
        assert info["l1"] == pytest.approx(diff.mean(), abs=1e-9)
        assert (info["psnr"] >= 99.0) == (diff.max() == 0.0)
        assert isinstance(info["reward_agree"], bool)
        assert isinstance(info["ball_agree"], bool) and isinstance(info["copy_ball_agree"], bool)
        for key in ("ball_px", "player_px", "opponent_px", "changed_l1"):
            for k in (key, f"copy_{key}"):
                assert info[k] is None or 0.0 <= info[k] <= 255.0
    # A perfect copy of the real frames after a resync: the stacks agree.
    synced = paired.resync()
    assert np.array_equal(synced, p_obs)
    _, _, _, _, info = paired.step(0)
    assert info["steps_since_sync"] == 1
    assert np.array_equal(info["dream_obs"][:3], p_obs[1:])
    paired.close()
    real.close()


def test_shipped_dream_tracks_the_ball_better_than_copying(env_kwargs: dict[str, Any]) -> None:
    # A held-out paired run, resynced every 8 steps: 4 steps after a sync the dream's ball
    # is nearer the real one than the ball of the synced frame is (copying, the floor).
    paired = gats_client.PairedPongEnv(**env_kwargs)
    paired.reset(seed=424_242)
    rng = np.random.default_rng(424_242)
    model, copy = [], []
    action = 0
    for t in range(480):
        if t % 6 == 0:
            action = int(rng.choice([0, 2, 3]))
        _, _, terminated, truncated, info = paired.step(action)
        has_both = info["ball_px"] is not None and info["copy_ball_px"] is not None
        if info["steps_since_sync"] == 4 and has_both:
            model.append(info["ball_px"])
            copy.append(info["copy_ball_px"])
        if terminated or truncated:
            paired.reset()
        elif info["steps_since_sync"] == 8:
            paired.resync()
    paired.close()
    assert len(model) >= 20, f"too few rollouts with a ball: {len(model)}"
    assert float(np.median(model)) < float(np.median(copy)), (np.median(model), np.median(copy))


def crisp_ball(frame: np.ndarray) -> bool:
    """A ball and nothing else on the playfield: 1-4 pixels more than 20 levels off the
    background (87) within a 3x3 box, between the walls and clear of the paddles' columns
    (the server's detector, server/src/env/objects.rs, narrowed; a blurred guess of where
    a ball might be is no ball)."""
    off = np.abs(frame[14:77, 14:70].astype(np.int16) - 87) > 20
    n = int(off.sum())
    if not 1 <= n <= 4:
        return False
    ys, xs = np.nonzero(off)
    return bool(ys.max() - ys.min() <= 2 and xs.max() - xs.min() <= 2)


def test_shipped_dream_serves(env_kwargs: dict[str, Any]) -> None:
    # Pong serves 14 steps after a reset and 16 after each point; a GDM without the serve
    # latent learnt "no ball" for those waits, and its dream never showed a ball at all.
    env = gats_client.DreamPongEnv(horizon=10_000, **env_kwargs)
    firsts, shown, steps = [], 0, 0
    for seed in (515, 516, 517, 518):
        obs, _ = env.reset(seed=seed)
        assert not crisp_ball(obs[-1]), "the reset frame shows no ball"
        rng = np.random.default_rng(seed)
        seen = []
        for _ in range(300):
            obs, _, terminated, truncated, _ = env.step(int(rng.choice([0, 2, 3])))
            seen.append(crisp_ball(obs[-1]))
            if terminated or truncated:
                break
        firsts.append(seen.index(True) if True in seen else None)
        shown += sum(seen)
        steps += len(seen)
    env.close()
    assert all(f is not None and f <= 100 for f in firsts), f"first ball at steps {firsts}"
    assert shown >= 0.05 * steps, f"a ball in {shown} of {steps} frames"


def test_plan_answers_for_an_obs_and_for_an_env(env_kwargs: dict[str, Any]) -> None:
    env = gats_client.RealPongEnv(**env_kwargs)
    obs, _ = env.reset(seed=2)
    conn = env.conn
    for depth, leaves, actions in [
        (0, 1, "distinct"),
        (1, 3, "distinct"),
        (2, 9, "distinct"),
        (2, 36, "all"),
    ]:
        p = conn.plan(obs, depth=depth, actions=actions)
        assert len(p["values"]) == 6 and p["leaves"] == leaves and p["depth"] == depth
        assert p["action"] == int(np.argmax(p["values"]))
        assert p["time_ms"] > 0
        if actions == "distinct" and depth > 0:
            # FIRE, RIGHTFIRE, LEFTFIRE take the values of NOOP, RIGHT, LEFT.
            assert p["expanded"] == [0, 2, 3]
            assert [p["values"][a] for a in (1, 4, 5)] == [p["values"][a] for a in (0, 2, 3)]
    # Same state through the session, same answer (noise seeded by the request), once the
    # ball is in play (while it is hidden the session also knows how long it has been gone).
    for _ in range(60):
        if shows_ball(obs[-1]):
            break
        obs, *_ = env.step(0)
    assert shows_ball(obs[-1]), "no serve within 60 steps"
    a, b = env.plan(depth=1, seed=4), conn.plan(obs, depth=1, seed=4)
    assert a["values"] == b["values"] and a["action"] == b["action"]
    u = conn.plan(obs, depth=2, planner="uct", simulations=20)
    # Each of the 20 simulations expands one node's six children in one model call.
    assert u["planner"] == "uct" and len(u["values"]) == 6
    assert 0 < u["model_calls"] <= 20 and u["leaves"] <= 1 + 6 * 20
    # H = 0 is plain DQN: the values are the leaf net's (Q by default) of the root.
    q0 = conn.plan(obs, depth=0)["values"]
    assert conn.plan(obs, depth=0)["values"] == q0
    env.close()


@pytest.fixture(scope="module")
def raw(server: Server) -> Iterator[tuple[zenoh.Session, str]]:
    conf = {"mode": "client", "connect": {"endpoints": [server.endpoint]}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    yield session, f"gats/{server.namespace}"
    session.close()


def ask(raw: tuple[zenoh.Session, str], key: str, body: dict[str, Any]) -> dict[str, Any]:
    session, prefix = raw
    replies = list(session.get(f"{prefix}/{key}", payload=msgpack.packb(body), timeout=10))
    assert len(replies) == 1
    r = replies[0]
    if r.ok is not None:
        return {"ok": msgpack.unpackb(r.ok.payload.to_bytes())}
    assert r.err is not None
    return dict(msgpack.unpackb(r.err.payload.to_bytes()))


def obs_body(shape: list[int], dtype: str = "uint8", n: int | None = None) -> dict[str, Any]:
    size = int(np.prod(shape)) if n is None else n
    return {"shape": shape, "dtype": dtype, "data": bytes(size)}


@pytest.mark.parametrize(
    ("key", "body", "code", "word"),
    [
        ("plan", {"obs": obs_body([4, 84, 83])}, "invalid_argument", "shape"),
        ("plan", {"obs": obs_body([4, 84, 84], "float32")}, "bad_request", "uint8"),
        ("plan", {"obs": obs_body([4, 84, 84], n=100)}, "invalid_argument", "bytes"),
        ("plan", {"obs": obs_body([4, 84, 84]), "depth": 99}, "invalid_argument", "maximum"),
        ("plan", {"obs": obs_body([4, 84, 84]), "planner": "mcts"}, "bad_request", "mcts"),
        ("plan", {"obs": obs_body([4, 84, 84]), "gamma": 2.0}, "invalid_argument", "gamma"),
        ("plan", {"depth": 1}, "invalid_argument", "exactly one"),
        ("plan", {"env_id": 999999}, "unknown_env", "999999"),
        ("plan", {"obs": obs_body([4, 84, 84]), "depth": -1}, "bad_request", ""),
        ("env/create", {"kind": "dream", "options": {"frameskip": 3}}, "invalid_argument", "frameskip"),
        ("env/create", {"kind": "real", "options": {"horizon": 5}}, "invalid_argument", "horizon"),
    ],
)
def test_bad_model_requests_get_typed_errors(
    raw: tuple[zenoh.Session, str],
    env_kwargs: dict[str, Any],
    key: str,
    body: dict[str, Any],
    code: str,
    word: str,
) -> None:
    bystander = gats_client.DreamPongEnv(**env_kwargs)
    bystander.reset(seed=0)
    reply = ask(raw, key, body)
    assert reply.get("code") == code, reply
    assert word in reply["message"]
    # The server keeps serving: a dream session goes on stepping.
    obs, *_ = bystander.step(1)
    assert obs.shape == (4, 84, 84)
    bystander.close()


def test_dream_step_before_reset_and_resync_on_real_are_refused(raw: tuple[zenoh.Session, str]) -> None:
    dream = ask(raw, "env/create", {"kind": "dream"})["ok"]["env_id"]
    reply = ask(raw, f"env/{dream}/step", {"action": 0})
    assert reply["code"] == "needs_reset"
    reply = ask(raw, f"env/{dream}/resync", {})
    assert reply["code"] == "invalid_argument" and "paired" in reply["message"]
    ask(raw, f"env/{dream}/reset", {"seed": 1})
    assert ask(raw, f"env/{dream}/step", {"action": 6})["code"] == "invalid_action"
    assert "ok" in ask(raw, f"env/{dream}/step", {"action": 5})
    ask(raw, f"env/{dream}/close", {})


def test_vector_dream_env_steps_in_one_batch(env_kwargs: dict[str, Any]) -> None:
    envs = gym.make_vec("gats/DreamPong-v0", num_envs=4, horizon=20, **env_kwargs)
    obs, _ = envs.reset(seed=3)
    assert obs.shape == (4, 4, 84, 84)
    for _ in range(5):
        obs, rewards, _, _, _ = envs.step(envs.action_space.sample())
        assert obs.shape == (4, 4, 84, 84) and rewards.shape == (4,)
    envs.close()


def poison(safetensors: Path) -> None:
    """Overwrites the first tensor of a safetensors file with NaNs (f16 or f32)."""
    raw = bytearray(safetensors.read_bytes())
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    name = next(k for k in header if k != "__metadata__")
    start, end = header[name]["data_offsets"]
    nan = b"\xff\x7f" if header[name]["dtype"] == "F16" else b"\xff\xff\xff\x7f"
    base = 8 + n
    raw[base + start : base + end] = nan * ((end - start) // len(nan))
    safetensors.write_bytes(bytes(raw))


@pytest.mark.parametrize("damage", ["missing", "truncated", "not-a-model", "nan"])
def test_bad_model_is_a_clear_startup_error(tmp_path: Path, damage: str) -> None:
    model = tmp_path / "m"
    if damage != "missing":
        model.mkdir()
        for f in MODEL.iterdir():
            (model / f.name).write_bytes(f.read_bytes())
        if damage == "truncated":
            gdm = model / "gdm.safetensors"
            gdm.write_bytes(gdm.read_bytes()[:1000])
        elif damage == "nan":
            poison(model / "rp.safetensors")
        else:
            (model / "meta.json").write_text("{}")
    proc = subprocess.run(
        [str(server_binary()), "--listen", "tcp/127.0.0.1:0", "--model", str(model)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert proc.returncode != 0
    assert "cannot load the model" in proc.stderr, proc.stderr
    word = {
        "missing": "meta.json",
        "truncated": "gdm.safetensors",
        "not-a-model": "metadata",
        "nan": "rp.safetensors",
    }[damage]
    assert word in proc.stderr, proc.stderr


def test_concurrent_resets_keep_the_server_up(server: Server, env_kwargs: dict[str, Any]) -> None:
    # A batched reset of many dream sessions reloads every emulator's ROM at once, each on
    # its own thread; ALE's loader is not thread-safe (this crashed the server once).
    envs = gym.make_vec("gats/DreamPong-v0", num_envs=32, **env_kwargs)
    for seed in range(3):
        obs, _ = envs.reset(seed=seed)
        assert obs.shape == (32, 4, 84, 84)
    envs.close()
    assert server.alive()
