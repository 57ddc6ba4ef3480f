"""Session event streams through a real server: a subscriber sees every operation of the
session it watches, in order, with what the session's client was answered."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import gats_client
from conftest import Server, start_server, stop_server
from gats_client import EventsMissed, RequestTimeout
from gats_client.events import EventStream


@pytest.fixture(scope="module")
def emulator_server() -> Iterator[Server]:
    s = start_server("--model", "emulator")
    yield s
    stop_server(s)


def test_a_paired_sessions_events_are_its_replies_in_order(emulator_server: Server) -> None:
    kw: dict[str, Any] = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    env = gats_client.PairedPongEnv(repeat_action_probability=0.0, **kw)
    try:
        with env.events() as stream:
            stream.wait_seen()
            obs, _ = env.reset(seed=3)
            steps = []
            for a in [2, 2, 3, 0, 3]:
                steps.append(env.step(a))
            env.conn.request(env.conn.keys.env(env.env_id, "resync"), {})
            first = stream.next(timeout=5)
            assert first["kind"] == "reset" and first["env_kind"] == "paired"
            assert first["seq"] == 1 and first["env_id"] == env.env_id
            assert np.array_equal(gats_client.protocol.to_array(first["result"]["obs"]), obs)
            for a, (o, r, term, trunc, _info) in zip([2, 2, 3, 0, 3], steps, strict=True):
                e = stream.next(timeout=5)
                assert (e["kind"], e["action"]) == ("step", a)
                res = e["result"]
                assert np.array_equal(gats_client.protocol.to_array(res["obs"]), o)
                assert (res["reward"], res["terminated"], res["truncated"]) == (r, term, trunc)
                dream = gats_client.protocol.to_array(res["info"]["paired"]["dream_obs"])
                # The emulator's dream, sticky actions off, is the real game.
                assert np.array_equal(dream, o)
            assert stream.next(timeout=5)["kind"] == "resync"
            with pytest.raises(RequestTimeout):
                stream.next(timeout=0.3)
            env.close()
            last = stream.next(timeout=5)
            assert last["kind"] == "close" and last["seq"] == 8
            with pytest.raises(StopIteration):
                next(stream)
    finally:
        env.close()


def test_a_subscriber_that_falls_behind_is_told_not_fed_a_gap(emulator_server: Server) -> None:
    kw: dict[str, Any] = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    env = gym.make("gats/RealPong-v0", **kw)
    inner = env.unwrapped
    assert isinstance(inner, gats_client.RealPongEnv)
    stream = EventStream(inner.conn, inner.env_id, capacity=4)
    try:
        stream.wait_seen()
        env.reset(seed=1)
        for _ in range(12):
            env.step(0)
        time.sleep(0.5)
        seen = [stream.next(timeout=5)["seq"] for _ in range(4)]
        assert seen == [1, 2, 3, 4]
        env.step(0)  # event 14 arrives; 5..13 were dropped at the full queue
        with pytest.raises(EventsMissed):
            stream.next(timeout=5)
    finally:
        stream.close()
        env.close()


@pytest.mark.parametrize("kind", ["real", "paired"])
def test_a_streamed_env_steps_as_the_queried_one(emulator_server: Server, kind: str) -> None:
    kw: dict[str, Any] = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    cls = gats_client.RealPongEnv if kind == "real" else gats_client.PairedPongEnv
    queried = cls(repeat_action_probability=0.25, **kw)
    streamed = cls(repeat_action_probability=0.25, stream=True, **kw)
    try:
        a, _ = queried.reset(seed=11)
        b, _ = streamed.reset(seed=11)
        assert np.array_equal(a, b)
        rng = np.random.default_rng(0)
        for _ in range(60):
            act = int(rng.integers(6))
            qa = queried.step(act)
            sa = streamed.step(act)
            assert np.array_equal(qa[0], sa[0])
            assert qa[1:4] == sa[1:4]
            assert qa[4]["elapsed_steps"] == sa[4]["elapsed_steps"]
            if kind == "paired":
                assert np.array_equal(qa[4]["dream_obs"], sa[4]["dream_obs"])
        # A failed streamed op is its typed error; the session is as it was.
        with pytest.raises(gats_client.InvalidAction):
            streamed.step(17)
        assert np.array_equal(streamed.step(0)[0], queried.step(0)[0])
    finally:
        queried.close()
        streamed.close()


def test_another_client_driving_a_streamed_session_is_an_error_not_a_wrong_step(
    emulator_server: Server,
) -> None:
    kw: dict[str, Any] = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    env = gats_client.RealPongEnv(stream=True, **kw)
    try:
        env.reset(seed=2)
        env.step(2)
        # A step by query: its event arrives where the streamed step's outcome is awaited.
        env.conn.request(env.conn.keys.env(env.env_id, "step"), {"action": 3})
        with pytest.raises(EventsMissed):
            env.step(2)
    finally:
        env.close()


def test_the_streamed_vector_env_matches_the_batched_one(emulator_server: Server) -> None:
    kw: dict[str, Any] = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    streamed = gym.make_vec("gats/RealPong-v0", num_envs=4, stream=True, max_episode_steps=30, **kw)
    plain = gym.make_vec("gats/RealPong-v0", num_envs=4, max_episode_steps=30, **kw)
    try:
        a, _ = streamed.reset(seed=7)
        b, _ = plain.reset(seed=7)
        assert np.array_equal(a, b)
        for t in range(45):  # past each sub-env's end: the autoreset goes through the stream
            acts = np.array([(t + i) % 6 for i in range(4)])
            sa, sr, st, su, _ = streamed.step(acts)
            pa, pr, pt, pu, _ = plain.step(acts)
            assert np.array_equal(sa, pa) and np.array_equal(sr, pr)
            assert np.array_equal(st, pt) and np.array_equal(su, pu)
    finally:
        streamed.close()
        plain.close()


def test_a_streamed_session_closed_under_its_client_is_unknown_env(emulator_server: Server) -> None:
    kw: dict[str, Any] = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    env = gats_client.RealPongEnv(stream=True, **kw)
    try:
        env.reset(seed=4)
        # Closed by query (as idle expiry would): the close event answers the next op.
        env.conn.request(env.conn.keys.env(env.env_id, "close"), {})
        with pytest.raises(gats_client.UnknownSession):
            env.step(0)
    finally:
        env.close()


def test_a_script_that_dies_with_streams_open_still_exits(emulator_server: Server) -> None:
    # Event stream subscribers still declared at interpreter exit deadlocked Zenoh's
    # shutdown: a script that raised with a streamed env (or an EventStream) open never
    # ended. It must end, with the exception's status.
    script = (
        "import gats_client\n"
        "from gats_client.events import EventStream\n"
        f"kw = {{'endpoint': {emulator_server.endpoint!r}, 'namespace': {emulator_server.namespace!r}}}\n"
        "env = gats_client.RealPongEnv(stream=True, **kw)\n"
        "env.reset(seed=0)\n"
        "other = gats_client.RealPongEnv(**kw)\n"
        "stream = EventStream(other.conn, other.env_id)\n"
        "raise RuntimeError('the script failed')\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1, out.stderr
    assert "RuntimeError: the script failed" in out.stderr
