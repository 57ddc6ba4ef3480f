"""One Zenoh session to a gats namespace, shared by every env that uses the same endpoint.

A namespace may be served by several ``gats-serve`` instances behind Zenoh routers (a
fleet): ``Connection`` gathers every server's ``info``, places each new session on the
least loaded one, sends a session's requests to the server that holds it (its keys
``gats/<ns>/srv/<server id>/...``), balances plans over the servers holding the model,
and follows the servers' liveliness tokens: a request to a server that leaves fails at
once with ``ServerGone``.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import json
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import zenoh

from . import protocol
from .errors import (
    GatsError,
    ProtocolVersionMismatch,
    RequestTimeout,
    ServerGone,
    ServerUnreachable,
    from_body,
)

#: Seconds a request waits for its reply unless told otherwise.
DEFAULT_TIMEOUT = 10.0

_lock = threading.Lock()
_sessions: dict[tuple[str, str | None], zenoh.Session] = {}


def resolve_endpoint(endpoint: str | None) -> str:
    """``endpoint``, else ``$GATS_ENDPOINT``, else ``tcp/127.0.0.1:7447``."""
    return endpoint or os.environ.get("GATS_ENDPOINT") or protocol.DEFAULT_ENDPOINT


def _open(endpoint: str, zenoh_config: str | None) -> zenoh.Session:
    key = (endpoint, zenoh_config)
    with _lock:
        session = _sessions.get(key)
        if session is not None:
            return session
        if zenoh_config is not None:
            config = zenoh.Config.from_file(zenoh_config)
        else:
            config = zenoh.Config.from_json5(
                json.dumps(
                    {
                        "mode": "client",
                        "connect": {"endpoints": [endpoint]},
                        "scouting": {"multicast": {"enabled": False}},
                    }
                )
            )
        try:
            session = zenoh.open(config)
        except zenoh.ZError as e:
            raise ServerUnreachable(
                f"cannot reach a gats server at {endpoint}: {e}. Is `gats-serve` running "
                f"(it listens on {protocol.DEFAULT_ENDPOINT} by default)?"
            ) from e
        _sessions[key] = session
        return session


@dataclass
class _Pending:
    """A request sent, its replies still to come."""

    key: str
    server: str
    token: zenoh.CancellationToken
    replies: Any
    start: float


class _Fleet:
    """What one process knows of a namespace's servers, shared by its connections: their
    last ``info``, the server of each session, the servers gone (their liveliness tokens
    dropped) and the requests in flight to each (cancelled when it goes)."""

    def __init__(self, session: zenoh.Session, keys: protocol.Keys, client_id: str) -> None:
        self.keys = keys
        self.lock = threading.Lock()
        self.servers: list[dict[str, Any]] = []
        self.owners: dict[int, str] = {}
        self.gone: set[str] = set()
        self.stale = False
        self.pending: dict[str, set[zenoh.CancellationToken]] = {}
        self.placing: Counter[str] = Counter()
        self.turn = itertools.count()
        self.alive: set[str] = set()
        # This process's token, held for its life (the fleets are never dropped): a server
        # closes the sessions this process created once the token has been gone for its
        # grace, so a crashed or killed process gives them back at once.
        self.token = session.liveliness().declare_token(keys.client_alive(client_id))
        self.subscriber = track_callback_subscriber(
            session.liveliness().declare_subscriber(keys.all_alive(), self._on_token, history=True)
        )
        # The tokens live now, before the first gathering (the subscriber's history
        # arrives in its own time).
        for reply in session.liveliness().get(keys.all_alive(), timeout=10.0):
            server = keys.alive_server(str(reply.ok.key_expr)) if reply.ok is not None else None
            if server is not None:
                with self.lock:
                    self.alive.add(server)

    def all_answered(self, answered: set[str]) -> bool:
        """Every server with a live token is among ``answered`` (and some token is live):
        a gathering of ``info``s need not wait for more. (Right after a server leaves, a
        router may still route a query to it for a while, and that query then only ends
        at its timeout.)"""
        with self.lock:
            return bool(self.alive) and self.alive <= answered

    def _on_token(self, sample: zenoh.Sample) -> None:
        server = self.keys.alive_server(str(sample.key_expr))
        if server is None:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                # New, or back (frozen or cut off past its lease, its sessions alive).
                self.alive.add(server)
                self.gone.discard(server)
                self.stale |= all(s.get("server_id") != server for s in self.servers)
                return
            self.gone.add(server)
            self.alive.discard(server)
            self.servers = [s for s in self.servers if s.get("server_id") != server]
            pending = list(self.pending.pop(server, ()))
        for token in pending:
            token.cancel()  # type: ignore[no-untyped-call]


_fleets: dict[tuple[str, str | None, str], _Fleet] = {}


def _fleet(
    session: zenoh.Session, key: tuple[str, str | None, str], keys: protocol.Keys, client_id: str
) -> _Fleet:
    with _lock:
        fleet = _fleets.get(key)
        if fleet is None:
            fleet = _fleets[key] = _Fleet(session, keys, client_id)
        return fleet


# Every subscriber with a Python callback still declared (the fleets', event streams not
# closed), by id: undeclared at exit. A lock of its own: fleets are made under `_lock`.
_callback_subscribers: dict[int, Any] = {}
_subscribers_lock = threading.Lock()


def track_callback_subscriber(subscriber: Any) -> Any:
    """Returns ``subscriber`` (one with a Python callback), to be undeclared at interpreter
    exit if :func:`undeclare_callback_subscriber` has not been called on it by then."""
    with _subscribers_lock:
        _callback_subscribers[id(subscriber)] = subscriber
    return subscriber


def undeclare_callback_subscriber(subscriber: Any) -> None:
    """Undeclares a subscriber of :func:`track_callback_subscriber` (once: again is a
    no-op)."""
    with _subscribers_lock:
        declared = _callback_subscribers.pop(id(subscriber), None) is not None
    if declared:
        subscriber.undeclare()


def _undeclare_callbacks() -> None:
    """A Python callback still declared when the interpreter exits deadlocks Zenoh's
    shutdown (the process never ends, after an uncaught exception too): every tracked
    subscriber goes first."""
    with _lock:
        _fleets.clear()
    with _subscribers_lock:
        subscribers = list(_callback_subscribers.values())
        _callback_subscribers.clear()
    for subscriber in subscribers:
        with contextlib.suppress(Exception):
            subscriber.undeclare()


# Before the interpreter waits for its threads (as concurrent.futures does): a plain
# atexit hook runs after that wait, too late.
_register = getattr(threading, "_register_atexit", atexit.register)
_register(_undeclare_callbacks)


def _gone(server: str, why: str = "its liveliness token was dropped") -> ServerGone:
    return ServerGone(f"server {server} is gone ({why})")


SCOPE_GRACE_S = 2.0
"""How long a request to a server whose liveliness token is live is sent again while
nobody answers at its own keys (``Connection.request_raw``; never past the timeout)."""


class _NobodyAtScope(ServerGone):
    """Nobody answered at a server's own keys: it has left and the news of its token has
    not arrived yet, or it has just come and its keys have not reached this client yet."""


def _foreign_error(key: str, raw: bytes, timed_out: bool, timeout: float) -> GatsError:
    """A non-gats error reply: Zenoh's own when the timeout ran out (its text says so, or
    ``timed_out``), else someone else's answer."""
    text = raw.decode("utf-8", "replace")
    if "timeout" in text.lower() or timed_out:
        return RequestTimeout(f"no reply on {key} within {timeout:.1f} s")
    return GatsError(f"zenoh error on {key}: {text}")


class Connection:
    """Typed request/reply over Zenoh queries to one server namespace."""

    def __init__(
        self,
        endpoint: str | None = None,
        namespace: str = protocol.DEFAULT_NAMESPACE,
        timeout: float = DEFAULT_TIMEOUT,
        zenoh_config: str | None = None,
    ) -> None:
        self.endpoint = resolve_endpoint(endpoint)
        self.namespace = namespace
        self.keys = protocol.Keys(namespace)
        self.timeout = float(timeout)
        config = zenoh_config or os.environ.get("GATS_ZENOH_CONFIG")
        self.session = _open(self.endpoint, config)
        # Who this process is to the server's per-client session quota: the Zenoh session's
        # id, shared by every env this process opens on the same endpoint.
        self.client_id = str(self.session.info.zid())
        self._fleet = _fleet(self.session, (self.endpoint, config, namespace), self.keys, self.client_id)
        self.server_info: dict[str, Any] = self.servers()[0]

    def servers(self) -> list[dict[str, Any]]:
        """Every server's ``info`` (one query all of them answer), by server id."""
        key = self.keys.fleet_info()
        replies = self.session.get(
            key,
            timeout=self.timeout,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        infos: list[dict[str, Any]] = []
        refused: GatsError | None = None
        answered: set[str] = set()
        for reply in replies:
            if reply.ok is not None:
                info = protocol.decode(reply.ok.payload.to_bytes())
                infos.append(info)
                answered.add(str(info.get("server_id", "")))
                if self._fleet.all_answered(answered):
                    break
            elif reply.err is not None:
                raw = reply.err.payload.to_bytes()
                try:
                    refused = from_body(protocol.decode(raw))
                except Exception:
                    refused = _foreign_error(key, raw, False, self.timeout)
        for info in infos:
            version = info.get("protocol_version")
            if version != protocol.PROTOCOL_VERSION:
                raise ProtocolVersionMismatch(
                    f"server at {self.endpoint} speaks protocol {version}, this client "
                    f"{protocol.PROTOCOL_VERSION}: upgrade the older side"
                )
        if not infos:
            raise refused or ServerUnreachable(
                f"no gats server answered on {key} (namespace {self.namespace!r} at "
                f"{self.endpoint}); is gats-serve running with that --namespace?"
            )
        infos.sort(key=lambda i: str(i.get("server_id", "")))
        with self._fleet.lock:
            self._fleet.servers = [i for i in infos if i.get("server_id", "") not in self._fleet.gone]
            self._fleet.stale = False
        return infos

    def owner(self, env_id: int) -> str:
        """The server holding session ``env_id``: the one it was created on (or that
        ``adopt`` named), else the only server; ``""`` (the unscoped keys) if unknown."""
        with self._fleet.lock:
            owner = self._fleet.owners.get(int(env_id))
            if owner is None and len(self._fleet.servers) == 1:
                owner = str(self._fleet.servers[0].get("server_id", ""))
        return owner or ""

    def accepts(self, server_id: str, feature: str) -> bool:
        """Whether server ``server_id`` lists the optional request field ``feature``
        (``protocol.NEWEST_FRAME``, ...) in its ``info``'s ``features``; for ``""`` (the
        unscoped keys), whether every known server does. A server predating a feature
        refuses it as an unknown field, and one this client has no ``info`` of is taken
        to predate it."""
        with self._fleet.lock:
            servers = list(self._fleet.servers)

        def lists(info: dict[str, Any]) -> bool:
            return feature in (info.get("features") or [])

        for info in servers:
            if str(info.get("server_id", "")) == server_id:
                return lists(info)
        return server_id == "" and bool(servers) and all(lists(i) for i in servers)

    def adopt(self, env_id: int, server_id: str) -> None:
        """Session ``env_id`` (made elsewhere) lives on server ``server_id``."""
        with self._fleet.lock:
            self._fleet.owners[int(env_id)] = server_id

    def servers_known(self) -> list[dict[str, Any]]:
        """The live servers as of the last ``servers()`` (no query)."""
        with self._fleet.lock:
            return list(self._fleet.servers)

    def check_alive(self, server: str) -> None:
        """Raises ``ServerGone`` if ``server`` has left."""
        if server:
            with self._fleet.lock:
                gone = server in self._fleet.gone
            if gone:
                raise _gone(server)

    def env_key(self, env_id: int, op: str) -> str:
        """The key of ``op`` on session ``env_id`` at its server."""
        return self.keys.server(self.owner(env_id)).env(env_id, op)

    def env_request(self, env_id: int, op: str, body: dict[str, Any] | None) -> Any:
        """A request to session ``env_id`` at its server."""
        owner = self.owner(env_id)
        reply = self.request(self.keys.server(owner).env(env_id, op), body, server=owner)
        if op == "close":
            with self._fleet.lock:
                self._fleet.owners.pop(int(env_id), None)
        return reply

    def request_raw(self, key: str, payload: bytes | None, server: str = "") -> Any:
        """Sends raw bytes, returns the decoded reply or raises the typed error; a request
        to ``server`` raises ``ServerGone`` as soon as that server leaves. Where nobody
        answers at the keys of a server whose token is live (it has just come, and its own
        queryables travel after its token and its ``info``), the request is sent again,
        backing off, for up to ``SCOPE_GRACE_S``: no server took it, so nothing is done twice."""
        start = time.monotonic()
        grace = min(SCOPE_GRACE_S, self.timeout)
        wait = 0.01
        while True:
            try:
                return self._receive(self._send(key, payload, server))
            except _NobodyAtScope:
                with self._fleet.lock:
                    alive = server in self._fleet.alive
                if not alive or time.monotonic() - start + wait > grace:
                    raise
                time.sleep(wait)
                wait = min(2 * wait, 0.2)

    def _send(self, key: str, payload: bytes | None, server: str) -> _Pending:
        token = zenoh.CancellationToken()
        if server:
            self.check_alive(server)
            with self._fleet.lock:
                self._fleet.pending.setdefault(server, set()).add(token)
        try:
            replies = self.session.get(key, payload=payload, timeout=self.timeout, cancellation_token=token)
        except zenoh.ZError as e:
            self._unregister(server, token)
            if token.is_cancelled:  # the server went while the query was being sent
                raise _gone(server) from None
            raise GatsError(f"zenoh error on {key}: {e}") from e
        return _Pending(key, server, token, replies, time.monotonic())

    def _unregister(self, server: str, token: zenoh.CancellationToken) -> None:
        """``token``'s request to ``server`` is no longer in flight."""
        if server:
            with self._fleet.lock:
                self._fleet.pending.get(server, set()).discard(token)

    def _receive(self, p: _Pending) -> Any:
        try:
            for reply in p.replies:
                if reply.ok is not None:
                    return protocol.decode(reply.ok.payload.to_bytes())
                err = reply.err
                if err is None:
                    continue
                raw = err.payload.to_bytes()
                try:
                    body = protocol.decode(raw)
                except Exception:
                    if p.token.is_cancelled:
                        break
                    timed_out = time.monotonic() - p.start >= 0.9 * self.timeout
                    raise _foreign_error(p.key, raw, timed_out, self.timeout) from None
                raise from_body(body)
        finally:
            self._unregister(p.server, p.token)
        if p.token.is_cancelled:
            raise _gone(p.server)
        if p.server and time.monotonic() - p.start < 0.9 * self.timeout:
            # Nobody answered at the server's own scope: it has left and the news of its
            # token has not arrived yet, or its keys have not reached us (request_raw).
            raise _NobodyAtScope(f"server {p.server} is gone (nobody answers at its keys)")
        waited = time.monotonic() - p.start
        if waited >= 0.9 * self.timeout:
            raise RequestTimeout(f"no reply on {p.key} within {self.timeout:.1f} s")
        raise ServerUnreachable(
            f"no gats server answered on {p.key} (namespace {self.namespace!r} at {self.endpoint}); "
            "is gats-serve running with that --namespace?"
        )

    def batch(self, ops: list[dict[str, Any]], newest_frame: bool = False) -> list[dict[str, Any]]:
        """Steps or resets many sessions (``protocol.batch_op``s): one query to each server
        holding some of them, all sent before any reply is awaited; the results in the
        order of ``ops``. With ``newest_frame`` a step result's ``obs`` is the session's
        newest frame alone (shape ``[1, 84, 84]``), for a caller that keeps the stacks; it
        is asked only of servers that list it (``accepts``), and an older server's results
        carry whole stacks, which the caller tells by ``obs`` ``shape[0]``."""
        groups: dict[str, list[int]] = {}
        for i, op in enumerate(ops):
            groups.setdefault(self.owner(op["env_id"]), []).append(i)
        sent = []
        for server, at in groups.items():
            newest = newest_frame and self.accepts(server, protocol.NEWEST_FRAME)
            body = protocol.batch_request([ops[i] for i in at], newest)
            key, payload = self.keys.server(server).batch(), protocol.encode(body)
            sent.append((at, key, payload, server, self._send(key, payload, server)))
        results: list[dict[str, Any]] = [{}] * len(ops)
        failed: GatsError | None = None
        for at, key, payload, server, p in sent:  # every reply taken (or failed) before any error is raised
            try:
                try:
                    got = self._receive(p)["results"]
                except _NobodyAtScope:  # not taken: sent again as one request is
                    got = self.request_raw(key, payload, server)["results"]
            except GatsError as e:
                failed = failed or e
                continue
            if len(got) != len(at):
                failed = failed or GatsError(f"a server answered {len(got)} results to {len(at)} ops")
                continue
            for i, r in zip(at, got, strict=True):
                results[i] = r
        if failed is not None:
            raise failed
        return results

    def _place(self, kind: str) -> str:
        """The live server offering ``kind`` with the least load (sessions, queued model
        work for model kinds, this connection's creates in flight), ties to the smaller id."""
        self.servers()
        with self._fleet.lock:
            servers = self._fleet.servers
            offering = [s for s in servers if kind in s.get("env_kinds", [])] or servers
            if not offering:
                raise ServerUnreachable("every server of the namespace has left")

            def load(s: dict[str, Any]) -> tuple[int, int]:
                busy = int(s.get("model_queue", 0)) if kind != "real" else 0
                sid = str(s.get("server_id", ""))
                return (int(s["sessions"]) + busy + self._fleet.placing[sid], int(s["sessions"]))

            return str(min(offering, key=load).get("server_id", ""))

    def plan(
        self,
        obs: Any = None,
        *,
        env_id: int | None = None,
        depth: int = 1,
        gamma: float = 0.99,
        planner: str = "tree",
        simulations: int = 64,
        seed: int | None = None,
        actions: str = "distinct",
    ) -> dict[str, Any]:
        """The server's planner on a ``(4, 84, 84)`` uint8 frame stack (or a session's
        current observation): ``{"action", "values", "leaves", "model_calls", "time_ms",
        "depth", "planner", "expanded"}``. ``actions="distinct"`` expands one action per
        distinct effect (Pong: NOOP, RIGHT, LEFT), ``"all"`` every one; ``values`` has
        one entry per action either way."""
        import numpy as np

        stack = None if obs is None else np.asarray(obs, dtype=np.uint8)

        def ask(server: str, digest: str | None = None) -> dict[str, Any]:
            body = protocol.plan_request(
                stack, env_id, depth, gamma, planner, simulations, seed, actions, digest
            )
            return dict(self.request(self.keys.server(server).plan(), body, server=server))

        if env_id is not None:
            return ask(self.owner(env_id))
        if self._fleet.stale:
            self.servers()
        with self._fleet.lock:
            digests = Counter(
                str(s["model"].get("digest", "")) for s in self._fleet.servers if s.get("model") is not None
            )
        if not digests:  # no server holds a model: let one say so
            return ask(str(self.server_info.get("server_id", "")))
        digest = min(digests, key=lambda d: (-digests[d], d))
        with self._fleet.lock:
            ids = [
                str(s["server_id"])
                for s in self._fleet.servers
                if s.get("model") is not None and s["model"].get("digest") == digest
            ]
        start = next(self._fleet.turn) % max(1, len(ids))
        gone: ServerGone | None = None
        for server in ids[start:] + ids[:start]:
            try:
                return ask(server, digest)
            except ServerGone as e:  # a stateless plan goes to the next server
                gone = e
        raise gone or ServerUnreachable(f"no live server holds model {digest}")

    def create(
        self, kind: str, options: dict[str, Any] | None = None, server: str | None = None
    ) -> dict[str, Any]:
        """Opens a session of ``kind`` on ``server`` (an id of ``servers()``), else on the
        least loaded server offering it; the reply of ``env/create``."""
        target = self._place(kind) if server is None else server
        with self._fleet.lock:
            self._fleet.placing[target] += 1
        try:
            created: dict[str, Any] = self.request(
                self.keys.server(target).create(),
                protocol.create_request(kind, options, self.client_id),
                server=target,
            )
        finally:
            with self._fleet.lock:
                self._fleet.placing[target] -= 1
        with self._fleet.lock:
            self._fleet.owners[int(created["env_id"])] = str(created.get("server_id", ""))
        return created

    def request(self, key: str, body: dict[str, Any] | None, server: str = "") -> Any:
        """Encodes ``body`` (None: empty payload), sends it, returns the decoded reply."""
        return self.request_raw(key, None if body is None else protocol.encode(body), server)
