"""Session event streams through a real server: a subscriber sees every operation of the
session it watches, in order, with what the session's client was answered."""

from __future__ import annotations

import time
from collections.abc import Iterator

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
    kw = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    env = gats_client.PairedPongEnv(repeat_action_probability=0.0, **kw)
    try:
        with env.events() as stream:
            time.sleep(0.5)  # the server sees the subscription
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
    kw = {"endpoint": emulator_server.endpoint, "namespace": emulator_server.namespace}
    env = gym.make("gats/RealPong-v0", **kw)
    inner = env.unwrapped
    assert isinstance(inner, gats_client.RealPongEnv)
    stream = EventStream(inner.conn, inner.env_id, capacity=4)
    try:
        time.sleep(0.5)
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
