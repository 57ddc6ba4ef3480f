"""A session's event stream: what the server publishes on ``gats/<ns>/env/<id>/events``
after each reset, step and resync of the session (and once when it closes), while
someone subscribes (``schemas/PROTOCOL.md``, "Event streams")."""

from __future__ import annotations

import queue
import time
from types import TracebackType
from typing import Any

import zenoh

from . import protocol
from .connection import Connection, track_callback_subscriber, undeclare_callback_subscriber
from .errors import EventsMissed, RequestTimeout


class EventStream:
    """Subscribes to one session's events and yields them as decoded dicts, in order.

    Each event is ``{env_id, seq, kind, env_kind, action?, result?}``; ``kind`` is
    ``"reset"``, ``"step"``, ``"resync"`` or ``"close"``, and ``result`` is what the
    session's client was answered (a reset's as a step with reward 0). ``seq`` counts the
    session's operations (an event with ``error``, a streamed operation that failed,
    repeats the last count): a jump past the next one raises :class:`EventsMissed` (the
    subscriber fell more than ``capacity`` events behind, or the network lost some), never
    a silent gap. The server starts publishing once it sees the subscription, a few
    milliseconds after it is declared (:meth:`wait_seen` waits for that). After the
    ``close`` event the stream ends.
    """

    def __init__(self, connection: Connection, env_id: int, capacity: int = 1024) -> None:
        self.conn = connection
        self.env_id = int(env_id)
        # At its server's key; a session whose server is not known (made by another
        # process, among several servers) is followed wherever it lives.
        self.server = connection.owner(self.env_id)
        if self.server or len(connection.servers_known()) <= 1:
            self.key = connection.env_key(self.env_id, "events")
        else:
            self.key = connection.keys.any_server_env(self.env_id, "events")
        self._queue: queue.Queue[bytes] = queue.Queue(maxsize=capacity)
        self._overflowed = False
        self._last_seq: int | None = None
        self._closed = False
        self._subscriber = track_callback_subscriber(
            connection.session.declare_subscriber(self.key, self._on_sample)
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            self._overflowed = True

    def wait_seen(self, timeout: float | None = None) -> None:
        """Waits until the server sees this subscription (it publishes from then on),
        asking ``env/<id>/watched``; ``RequestTimeout`` after ``timeout`` seconds (default:
        the connection's)."""
        limit = self.conn.timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        while not self.conn.env_request(self.env_id, "watched", {})["watched"]:
            if time.monotonic() > deadline:
                raise RequestTimeout(f"the server never saw the subscription to {self.key}")
            time.sleep(0.005)

    def next(self, timeout: float | None = None) -> dict[str, Any]:
        """The next event, waiting up to ``timeout`` seconds (None: forever)."""
        if self._closed:
            raise StopIteration
        start = time.monotonic()
        while True:
            # In slices, so that a server that leaves ends the wait at once.
            left = None if timeout is None else timeout - (time.monotonic() - start)
            try:
                raw = self._queue.get(timeout=0.1 if left is None else max(0.0, min(left, 0.1)))
                break
            except queue.Empty:
                self.conn.check_alive(self.server)
                if left is not None and left <= 0.1:
                    waited = time.monotonic() - start
                    raise RequestTimeout(f"no event on {self.key} within {waited:.1f} s") from None
        event: dict[str, Any] = protocol.decode(raw)
        seq = int(event["seq"])
        # A failed streamed op ran nothing: its event repeats the count.
        step = 0 if event.get("error") is not None else 1
        if self._last_seq is not None and seq != self._last_seq + step:
            why = "this subscriber fell behind" if self._overflowed else "events were lost"
            raise EventsMissed(f"{self.key}: event {seq} after {self._last_seq} ({why})")
        self._last_seq = seq
        if event["kind"] == "close":
            self._closed = True
        return event

    def __iter__(self) -> EventStream:
        return self

    def __next__(self) -> dict[str, Any]:
        return self.next()

    def close(self) -> None:
        """Unsubscribes (the server stops publishing when no one else listens)."""
        undeclare_callback_subscriber(self._subscriber)

    def __enter__(self) -> EventStream:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
