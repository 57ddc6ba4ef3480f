"""One Zenoh session to a gats server, shared by every env that uses the same endpoint."""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any

import zenoh

from . import protocol
from .errors import (
    GatsError,
    ProtocolVersionMismatch,
    RequestTimeout,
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
        self.session = _open(self.endpoint, zenoh_config or os.environ.get("GATS_ZENOH_CONFIG"))
        # Who this process is to the server's per-client session quota: the Zenoh session's
        # id, shared by every env this process opens on the same endpoint.
        self.client_id = str(self.session.info.zid())
        self.server_info: dict[str, Any] = self.request(self.keys.info(), None)
        version = self.server_info.get("protocol_version")
        if version != protocol.PROTOCOL_VERSION:
            raise ProtocolVersionMismatch(
                f"server at {self.endpoint} speaks protocol {version}, this client "
                f"{protocol.PROTOCOL_VERSION}: upgrade the older side"
            )

    def request_raw(self, key: str, payload: bytes | None) -> Any:
        """Sends raw bytes, returns the decoded reply or raises the typed error."""
        start = time.monotonic()
        replies = self.session.get(key, payload=payload, timeout=self.timeout)
        for reply in replies:
            if reply.ok is not None:
                return protocol.decode(reply.ok.payload.to_bytes())
            err = reply.err
            if err is None:
                continue
            raw = err.payload.to_bytes()
            try:
                body = protocol.decode(raw)
            except Exception:
                # Not a gats error body: Zenoh's own error reply, sent on timeout.
                text = raw.decode("utf-8", "replace")
                if "timeout" in text.lower() or time.monotonic() - start >= 0.9 * self.timeout:
                    raise RequestTimeout(f"no reply on {key} within {self.timeout:.1f} s") from None
                raise GatsError(f"zenoh error on {key}: {text}") from None
            raise from_body(body)
        waited = time.monotonic() - start
        if waited >= 0.9 * self.timeout:
            raise RequestTimeout(f"no reply on {key} within {self.timeout:.1f} s")
        raise ServerUnreachable(
            f"no gats server answered on {key} (namespace {self.namespace!r} at {self.endpoint}); "
            "is gats-serve running with that --namespace?"
        )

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
        body = protocol.plan_request(stack, env_id, depth, gamma, planner, simulations, seed, actions)
        reply: dict[str, Any] = self.request(self.keys.plan(), body)
        return reply

    def create(self, kind: str, options: dict[str, Any] | None = None) -> dict[str, Any]:
        """Opens a session of ``kind``; the reply of ``env/create``."""
        created: dict[str, Any] = self.request(
            self.keys.create(), protocol.create_request(kind, options, self.client_id)
        )
        return created

    def request(self, key: str, body: dict[str, Any] | None) -> Any:
        """Encodes ``body`` (None: empty payload), sends it, returns the decoded reply."""
        return self.request_raw(key, None if body is None else protocol.encode(body))
