"""Scale-out from Python: Zenoh's router (in this process, router mode of the zenoh
package) with two gats-serve joined to it; the client knows only the router."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

import gats_client
from conftest import Server, listening_session, start_server, stop_server
from gats_client import errors

NS = "pyfleet"


@pytest.fixture()
def fleet() -> Iterator[tuple[str, list[Server]]]:
    router, endpoint = listening_session("router")
    servers: list[Server] = []
    try:
        for _ in range(2):
            servers.append(
                start_server("--model", "copy", "--connect", endpoint, namespace=NS, endpoint=None)
            )
        yield endpoint, servers
    finally:
        for s in servers:
            if s.alive():
                stop_server(s)
        router.close()


def wait_for_servers(conn: gats_client.Connection, n: int) -> list[dict[str, object]]:
    deadline = time.monotonic() + 10
    while True:
        infos = conn.servers()
        if len(infos) >= n or time.monotonic() > deadline:
            return infos
        time.sleep(0.05)


def test_a_vector_env_spreads_plans_balance_and_a_lost_server_fails_fast(
    fleet: tuple[str, list[Server]],
) -> None:
    endpoint, servers = fleet
    conn = gats_client.Connection(endpoint, NS, timeout=10.0)
    infos = wait_for_servers(conn, 2)
    ids = sorted(str(i["server_id"]) for i in infos)
    assert len(ids) == 2, infos

    venv = gats_client.DreamPongVectorEnv(4, endpoint=endpoint, namespace=NS)
    owners = [venv.conn.owner(e) for e in venv.env_ids]
    assert sorted(owners) == sorted(ids * 2), owners
    named = gats_client.RealPongEnv(endpoint=endpoint, namespace=NS, server=ids[1])
    assert named.conn.owner(named.env_id) == ids[1]
    named.close()
    obs, _ = venv.reset(seed=1)
    assert obs.shape == (4, 4, 84, 84)
    venv.step(np.array([0, 2, 3, 0]))

    stack = np.zeros((4, 84, 84), dtype=np.uint8)
    for _ in range(6):
        conn.plan(stack, depth=1)
    served = {str(i["server_id"]): int(i["plans_served"]) for i in conn.servers()}
    assert served == dict.fromkeys(ids, 3), served

    # The server spawned first is killed: the vector env's step (which needs both) fails
    # fast and typed; a single env on the other server keeps stepping; new envs go there.
    servers[0].proc.send_signal(signal.SIGKILL)
    servers[0].proc.wait(timeout=10)
    deadline = time.monotonic() + 5
    while True:
        try:
            venv.step(np.array([0, 0, 0, 0]))
        except errors.ServerGone as e:
            gone = next(i for i in ids if i in str(e))
            break
        assert time.monotonic() < deadline, "the vector env never saw its server go"
    survivor = next(i for i in ids if i != gone)
    env = gats_client.RealPongEnv(endpoint=endpoint, namespace=NS)
    assert env.conn.owner(env.env_id) == survivor
    with pytest.raises(errors.ServerGone):
        gats_client.RealPongEnv(endpoint=endpoint, namespace=NS, server=gone)
    env.reset(seed=3)
    env.step(2)
    t = time.monotonic()
    with pytest.raises(errors.ServerGone):
        venv.step(np.array([0, 0, 0, 0]))
    assert time.monotonic() - t < 0.5, "a gone server's requests fail at once"
    conn.plan(stack, depth=1)  # plans go on, on the survivor
    env.close()
    venv.close()


def made_up_info(namespace: str, server_id: str) -> bytes:
    """The encoded ``info`` of a made-up real-env server of this protocol version that
    lists no ``features`` (as one from before them)."""
    from gats_client import protocol

    return protocol.encode(
        {
            "server": "gats-serve",
            "server_id": server_id,
            "protocol_version": protocol.PROTOCOL_VERSION,
            "namespace": namespace,
            "env_kinds": ["real"],
            "sessions": 0,
            "max_sessions": 4,
        }
    )


def test_a_server_whose_own_keys_come_late_is_not_taken_for_gone() -> None:
    """A made-up server whose token and fleet ``info`` are there at once and whose own
    (scoped) ``info`` queryable comes 0.6 s later, as a just-started server's declarations
    may reach a client: the first request to it waits for its keys instead of raising
    ``ServerGone``; once its token is gone the same request raises it."""
    from gats_client import protocol
    from gats_client.connection import Connection

    fake, endpoint = listening_session("peer")
    keys, sid = protocol.Keys("late"), "late-1"
    info = made_up_info("late", sid)
    token = fake.liveliness().declare_token(f"{keys.base}/alive/{sid}")
    answer = fake.declare_queryable(keys.fleet_info(), lambda q: q.reply(q.key_expr, info))
    late: list[zenoh.Queryable[None]] = []
    try:
        t0 = time.monotonic()
        conn = Connection(endpoint=endpoint, namespace="late")
        assert time.monotonic() - t0 < 0.6, "connecting outlasted the late keys"
        timer = threading.Timer(
            0.6 - (time.monotonic() - t0),
            lambda: late.append(
                fake.declare_queryable(keys.server(sid).info(), lambda q: q.reply(q.key_expr, info))
            ),
        )
        timer.start()
        got = conn.request(keys.server(sid).info(), None, server=sid)
        assert got["server_id"] == sid
        assert time.monotonic() - t0 >= 0.6, "answered before its key existed"
        timer.join()
        late[0].undeclare()
        token.undeclare()
        t1 = time.monotonic()
        with pytest.raises(errors.ServerGone, match=sid):
            conn.request(keys.server(sid).info(), None, server=sid)
        assert time.monotonic() - t1 < 5.0
        conn.session.close()
    finally:
        answer.undeclare()
        fake.close()


def test_newest_frames_are_asked_only_of_servers_that_list_them() -> None:
    """A made-up server of protocol version 2 from before ``newest_frame``: its ``info``
    lists no ``features`` and its batch requests are strict (an unknown field is a
    ``bad_request``, as every request of the protocol is). A batch asking for newest
    frames reaches it as a plain one and comes back as whole stacks."""
    from gats_client import protocol
    from gats_client.connection import Connection

    fake, endpoint = listening_session("peer")
    keys, sid = protocol.Keys("old"), "old-1"
    info = made_up_info("old", sid)
    asked: list[set[str]] = []

    def answer(q: zenoh.Query) -> None:
        key = str(q.key_expr)
        if key.endswith("/info"):
            q.reply(q.key_expr, info)
            return
        body = protocol.decode(q.payload.to_bytes() if q.payload is not None else b"")
        asked.append(set(body))
        if set(body) != {"ops"}:
            refused = {"code": "bad_request", "message": f"unknown field in {sorted(body)}"}
            q.reply_err(protocol.encode(refused))
            return
        stack = {"shape": [4, 84, 84], "dtype": "uint8"}
        results = [
            {
                "ok": {
                    "obs": {**stack, "data": bytes([op["env_id"]]) * (4 * 84 * 84)},
                    "reward": 0.0,
                    "terminated": False,
                    "truncated": False,
                    "info": {},
                }
            }
            for op in body["ops"]
        ]
        q.reply(q.key_expr, protocol.encode({"results": results}))

    token = fake.liveliness().declare_token(f"{keys.base}/alive/{sid}")
    queryable = fake.declare_queryable(f"{keys.base}/**", answer)
    try:
        conn = Connection(endpoint=endpoint, namespace="old")
        assert not conn.accepts(sid, protocol.NEWEST_FRAME)
        ops = [protocol.batch_op(3, action=0), protocol.batch_op(5, action=1)]
        got = conn.batch(ops, newest_frame=True)
        assert asked == [{"ops"}]
        assert [(r["ok"]["obs"]["shape"], r["ok"]["obs"]["data"][0]) for r in got] == [
            ([4, 84, 84], 3),
            ([4, 84, 84], 5),
        ]
        conn.session.close()
    finally:
        queryable.undeclare()
        token.undeclare()
        fake.close()
