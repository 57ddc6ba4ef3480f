"""Bad input through the real server: each gets its typed error reply, and the server
keeps serving every other session (checked after each case on a bystander env)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

import gats_client
from conftest import Server, start_server, stop_server
from gats_client import errors

Raw = tuple[zenoh.Session, str]


@pytest.fixture(scope="module")
def raw(server: Server) -> Iterator[Raw]:
    conf = {"mode": "client", "connect": {"endpoints": [server.endpoint]}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    yield session, f"gats/{server.namespace}"
    session.close()


@pytest.fixture(scope="module")
def bystander(env_kwargs: dict[str, Any]) -> Iterator[gats_client.RealPongEnv]:
    env = gats_client.RealPongEnv(noop_max=0, repeat_action_probability=0.0, **env_kwargs)
    env.reset(seed=3)
    yield env
    env.close()


def ask(raw: Raw, key: str, payload: bytes | None) -> tuple[str, dict[str, Any]]:
    session, prefix = raw
    replies = list(session.get(f"{prefix}/{key}", payload=payload, timeout=10))
    assert len(replies) == 1, f"expected exactly one reply, got {len(replies)}"
    r = replies[0]
    if r.ok is not None:
        return "ok", msgpack.unpackb(r.ok.payload.to_bytes())
    assert r.err is not None
    return "err", msgpack.unpackb(r.err.payload.to_bytes())


def expect_error(raw: Raw, key: str, payload: bytes | None, code: str, *words: str) -> str:
    kind, body = ask(raw, key, payload)
    assert kind == "err", f"expected {code}, got an ok reply with fields {sorted(body)}"
    assert body["code"] == code, body
    for w in words:
        assert w in body["message"], body
    return str(body["message"])


def new_env(raw: Raw, **options: Any) -> int:
    kind, body = ask(raw, "env/create", msgpack.packb({"kind": "real", "options": options}))
    assert kind == "ok", body
    return int(body["env_id"])


@pytest.fixture(autouse=True)
def bystander_keeps_working(bystander: gats_client.RealPongEnv) -> Iterator[None]:
    yield
    obs, *_ = bystander.step(2)
    assert obs.shape == (4, 84, 84)


def test_malformed_msgpack(raw: Raw) -> None:
    expect_error(raw, "env/create", b"\xc1\xff not msgpack", "bad_request", "map")
    # A map header whose contents are cut short.
    expect_error(raw, "env/create", b"\x82\xa4kind", "bad_request", "CreateRequest")
    expect_error(raw, "env/create", b"", "bad_request", "empty")


def test_wrong_field_types(raw: Raw) -> None:
    env = new_env(raw)
    expect_error(raw, f"env/{env}/reset", msgpack.packb({"seed": "forty-two"}), "bad_request", "ResetRequest")
    ask(raw, f"env/{env}/reset", msgpack.packb({}))
    expect_error(raw, f"env/{env}/step", msgpack.packb({"action": [1, 2]}), "bad_request", "StepRequest")
    expect_error(raw, f"env/{env}/step", msgpack.packb({"action": 1.5}), "bad_request")
    expect_error(raw, "env/create", msgpack.packb({"kind": "imaginary"}), "bad_request", "imaginary")
    expect_error(raw, f"env/{env}/step", msgpack.packb([1]), "bad_request")


def test_missing_payload_and_fields(raw: Raw) -> None:
    env = new_env(raw)
    expect_error(raw, f"env/{env}/step", None, "bad_request")
    expect_error(raw, f"env/{env}/step", msgpack.packb({}), "bad_request", "action")


def test_unknown_fields_are_refused_by_name(raw: Raw) -> None:
    expect_error(
        raw,
        "env/create",
        msgpack.packb({"kind": "real", "options": {"repeat_action_probabilty": 0.0}}),
        "bad_request",
        "repeat_action_probabilty",
    )
    env = new_env(raw)
    expect_error(raw, f"env/{env}/step", msgpack.packb({"action": 0, "turbo": True}), "bad_request", "turbo")


def test_out_of_range_options(raw: Raw) -> None:
    expect_error(
        raw,
        "env/create",
        msgpack.packb({"kind": "real", "options": {"frameskip": 0}}),
        "invalid_argument",
        "frameskip",
    )
    expect_error(
        raw,
        "env/create",
        msgpack.packb({"kind": "real", "options": {"repeat_action_probability": 2.0}}),
        "invalid_argument",
        "repeat_action_probability",
    )


def test_invalid_action(raw: Raw, env_kwargs: dict[str, Any]) -> None:
    env = new_env(raw)
    ask(raw, f"env/{env}/reset", msgpack.packb({"seed": 1}))
    expect_error(raw, f"env/{env}/step", msgpack.packb({"action": 6}), "invalid_action", "Discrete(6)")
    expect_error(raw, f"env/{env}/step", msgpack.packb({"action": -1}), "invalid_action")
    # The session is unharmed: a valid action still steps it.
    assert ask(raw, f"env/{env}/step", msgpack.packb({"action": 1}))[0] == "ok"
    client_env = gats_client.RealPongEnv(**env_kwargs)
    client_env.reset(seed=0)
    with pytest.raises(errors.InvalidAction):
        client_env.step(99)
    with pytest.raises(errors.InvalidAction):
        client_env.step(np.array([1, 2]))
    client_env.close()


def test_unknown_env_id(raw: Raw, env_kwargs: dict[str, Any]) -> None:
    for op in ("reset", "step", "render", "close"):
        body = msgpack.packb({"action": 0} if op == "step" else {})
        expect_error(raw, f"env/987654/{op}", body, "unknown_env", "987654")
    env = gats_client.RealPongEnv(**env_kwargs)
    env.close()
    with pytest.raises(errors.UnknownSession):
        env.reset()


def test_unknown_key(raw: Raw) -> None:
    expect_error(raw, "env/1/jump", msgpack.packb({}), "unsupported", "env/1/jump")


def test_step_before_reset_and_after_termination(raw: Raw) -> None:
    env = new_env(raw, max_episode_steps=1, noop_max=0)
    expect_error(raw, f"env/{env}/step", msgpack.packb({"action": 0}), "needs_reset", "never reset")
    ask(raw, f"env/{env}/reset", msgpack.packb({"seed": 0}))
    kind, body = ask(raw, f"env/{env}/step", msgpack.packb({"action": 0}))
    assert kind == "ok" and body["truncated"]
    expect_error(raw, f"env/{env}/step", msgpack.packb({"action": 0}), "needs_reset", "ended")
    ask(raw, f"env/{env}/reset", msgpack.packb({}))
    assert ask(raw, f"env/{env}/step", msgpack.packb({"action": 0}))[0] == "ok"


def test_oversized_payload(raw: Raw) -> None:
    huge = msgpack.packb({"action": 0, "pad": b"x" * (2 << 20)})
    expect_error(raw, "env/1/step", huge, "payload_too_large", "limit")


def test_dream_without_model_is_unsupported() -> None:
    bare = start_server("--no-model", namespace="bare")
    try:
        conf = {"mode": "client", "connect": {"endpoints": [bare.endpoint]}}
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        raw = (session, "gats/bare")
        for kind in ("dream", "paired"):
            expect_error(raw, "env/create", msgpack.packb({"kind": kind}), "unsupported", kind, "--model")
        expect_error(raw, "plan", msgpack.packb({"depth": 1}), "unsupported", "model")
        assert ask(raw, "info", None)[1]["env_kinds"] == ["real"]
        session.close()
    finally:
        stop_server(bare)


def test_batch_errors_are_per_op(raw: Raw) -> None:
    good = new_env(raw)
    ops = [{"env_id": good, "reset": True, "seed": 1}, {"env_id": 424242, "action": 0}]
    kind, body = ask(raw, "env/batch", msgpack.packb({"ops": ops}))
    assert kind == "ok"
    first, second = body["results"]
    assert "ok" in first and first["ok"]["obs"]["shape"] == [4, 84, 84]
    assert second["error"]["code"] == "unknown_env"
    dup = [{"env_id": good, "action": 0}, {"env_id": good, "action": 1}]
    expect_error(raw, "env/batch", msgpack.packb({"ops": dup}), "invalid_argument", "twice")


def test_concurrent_clients_are_all_served(env_kwargs: dict[str, Any]) -> None:
    failures: list[BaseException] = []

    def play(seed: int) -> None:
        try:
            env = gats_client.RealPongEnv(**env_kwargs)
            env.reset(seed=seed)
            for i in range(100):
                env.step(i % 6)
            env.close()
        except BaseException as e:
            failures.append(e)

    threads = [threading.Thread(target=play, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not failures, failures


def test_too_many_sessions_and_idle_expiry() -> None:
    s = start_server(
        "--max-sessions", "2", "--max-sessions-per-client", "2", "--idle-timeout", "1", namespace="small"
    )
    try:
        kw: dict[str, Any] = {"endpoint": s.endpoint, "namespace": s.namespace}
        a, b = gats_client.RealPongEnv(**kw), gats_client.RealPongEnv(**kw)
        with pytest.raises(errors.TooManySessions, match="maximum of 2"):
            gats_client.RealPongEnv(**kw)
        a.close()  # closing frees a place
        c = gats_client.RealPongEnv(**kw)
        c.reset(seed=0)
        # Idle sessions are closed after the timeout; used ones are kept.
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            c.step(0)
            time.sleep(0.2)
        with pytest.raises(errors.UnknownSession):
            b.reset()
        c.step(0)
        c.close()
    finally:
        stop_server(s)


def test_one_client_cannot_take_every_session() -> None:
    # This process is one client (its Zenoh session); another process is another.
    s = start_server("--max-sessions", "4", namespace="quota")
    try:
        kw: dict[str, Any] = {"endpoint": s.endpoint, "namespace": s.namespace}
        envs = [gats_client.RealPongEnv(**kw) for _ in range(2)]  # half of 4 by default
        assert envs[0].conn.server_info["max_sessions_per_client"] == 2
        with pytest.raises(errors.TooManySessions, match="this client holds its maximum of 2"):
            gats_client.RealPongVectorEnv(num_envs=1, **kw)
        other = (
            "import gats_client, sys\n"
            f"env = gats_client.RealPongEnv(endpoint={s.endpoint!r}, namespace={s.namespace!r})\n"
            "env.reset(seed=1); env.step(0); env.close(); print('stepped')\n"
        )
        out = subprocess.run([sys.executable, "-c", other], capture_output=True, text=True, timeout=60)
        assert out.stdout.strip() == "stepped", out.stderr
        envs.pop().close()  # closing frees a place in this client's quota
        envs.append(gats_client.RealPongEnv(**kw))
        for env in envs:
            env.close()
    finally:
        stop_server(s)


def test_server_unreachable_and_timeout() -> None:
    with pytest.raises(errors.ServerUnreachable, match="gats-serve"):
        gats_client.RealPongEnv(endpoint="tcp/127.0.0.1:1")
    # A queryable that never answers: the client gives up after its timeout.
    s = start_server(namespace="live")
    conf = {
        "mode": "peer",
        "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "connect": {"endpoints": [s.endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }
    silent = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    held: list[zenoh.Query] = []
    q = silent.declare_queryable("gats/silent/**", held.append)
    try:
        with pytest.raises(errors.RequestTimeout):
            gats_client.RealPongEnv(endpoint=s.endpoint, namespace="silent", timeout=0.5)
        # A namespace nobody serves gets zero replies at once: unreachable, not a timeout.
        t = time.monotonic()
        with pytest.raises(errors.ServerUnreachable, match="nobody"):
            gats_client.RealPongEnv(endpoint=s.endpoint, namespace="nobody", timeout=5)
        assert time.monotonic() - t < 4
    finally:
        q.undeclare()
        silent.close()
        stop_server(s)


def test_protocol_version_mismatch(env_kwargs: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(gats_client.protocol, "PROTOCOL_VERSION", 999)
    with pytest.raises(errors.ProtocolVersionMismatch, match="999"):
        gats_client.RealPongEnv(**env_kwargs)
