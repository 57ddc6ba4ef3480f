"""Streamed stepping: a session's resets and steps published on ``gats/<ns>/env/<id>/act``
(``StreamOp``) and their outcomes taken from its event stream, instead of one query per
operation (``schemas/PROTOCOL.md``, "Streamed stepping")."""

from __future__ import annotations

from typing import Any

import zenoh

from . import protocol
from .connection import Connection
from .errors import EventsMissed, RequestTimeout, UnknownSession, from_body
from .events import EventStream


class Streamer:
    """One session driven by publication. The event stream is subscribed first and the
    server asked (``env/<id>/watched``) until it sees the subscription, so that no
    outcome is published before it can arrive; then each operation is one publication
    and the next event. An outcome that does not answer the operation sent (another
    client drove the session, or events were lost) raises :class:`EventsMissed`; a
    failed operation raises its typed error and leaves the session as it was; no outcome
    within the connection's timeout raises :class:`RequestTimeout`."""

    def __init__(self, conn: Connection, env_id: int, capacity: int = 64) -> None:
        self.conn = conn
        self.env_id = int(env_id)
        self.events = EventStream(conn, self.env_id, capacity)
        # Block, not Zenoh's default Drop: an op waits for room rather than vanish.
        self.publisher = conn.session.declare_publisher(
            conn.env_key(self.env_id, "act"), congestion_control=zenoh.CongestionControl.BLOCK
        )
        try:
            self.events.wait_seen()
        except RequestTimeout:
            self.close()
            raise

    def send(self, op: dict[str, Any]) -> None:
        """Publishes one operation (its outcome is :meth:`receive`'s)."""
        self.publisher.put(protocol.encode(op))

    def receive(self, op: dict[str, Any]) -> dict[str, Any]:
        """The outcome of ``op``, sent before: the ``StepReply`` (a reset's as a step)."""
        event = self.events.next(timeout=self.conn.timeout)
        while event["kind"] == "resync":  # a resync query's, not an outcome of ours
            event = self.events.next(timeout=self.conn.timeout)
        kind = "reset" if op.get("reset") else "step"
        if event["kind"] == "close":
            raise UnknownSession(f"env {self.env_id} was closed (by its client, or for idling)")
        if event.get("error") is not None:
            raise from_body(event["error"])
        if event["kind"] != kind or event.get("action") != op.get("action"):
            raise EventsMissed(
                f"{self.events.key}: a {event['kind']} of action {event.get('action')} answered a "
                f"{kind} of action {op.get('action')} (does another client drive this session?)"
            )
        result: dict[str, Any] = event["result"]
        return result

    def run(self, op: dict[str, Any]) -> dict[str, Any]:
        self.send(op)
        return self.receive(op)

    def close(self) -> None:
        self.events.close()
        self.publisher.undeclare()  # type: ignore[no-untyped-call]
