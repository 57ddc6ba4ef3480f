"""The ``GatsError`` family: every failure a client can see, one class per cause."""

from __future__ import annotations


class GatsError(Exception):
    """Base class of every gats client error. ``code`` is the server's error code."""

    code: str = "client"

    def __init__(self, message: str, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code


class ServerUnreachable(GatsError):
    """No gats server answered: it is not running, or not at that endpoint/namespace."""

    code = "unreachable"


class RequestTimeout(GatsError):
    """The server did not answer within the timeout."""

    code = "timeout"


class EventsMissed(GatsError):
    """An event stream skipped events (its subscriber fell behind, or they were lost)."""

    code = "events_missed"


class ProtocolVersionMismatch(GatsError):
    """The server speaks another protocol version than this client."""

    code = "version_mismatch"


class BadRequest(GatsError):
    """The server could not decode the request (a client bug, or a hand-made payload)."""

    code = "bad_request"


class InvalidArgument(GatsError):
    """An option or argument is out of range."""

    code = "invalid_argument"


class InvalidAction(GatsError):
    """The action is not in the env's action space."""

    code = "invalid_action"


class UnknownSession(GatsError):
    """The env id is unknown to the server (closed, or expired after idling)."""

    code = "unknown_env"


class NeedsReset(GatsError):
    """Step before the first reset, or after the episode ended."""

    code = "needs_reset"


class PayloadTooLarge(GatsError):
    """The request exceeds the server's payload limit."""

    code = "payload_too_large"


class TooManySessions(GatsError):
    """The server holds its maximum number of sessions."""

    code = "too_many_sessions"


class Unsupported(GatsError):
    """The server does not offer this (for instance a dream env without a model)."""

    code = "unsupported"


class Overloaded(GatsError):
    """The server admits no more requests of this kind right now; nothing was done, retry."""

    code = "overloaded"


class ModelMismatch(GatsError):
    """The plan named a model digest the server does not hold."""

    code = "model_mismatch"


class ServerGone(GatsError):
    """The server holding the session (or asked) left: its liveliness token is gone (it
    stopped, crashed, or was cut off or frozen past its lease). A stopped server's
    sessions are lost; one whose token comes back is reachable again. Other servers'
    sessions are not affected; new envs go to the servers still there."""

    code = "server_gone"


class ServerError(GatsError):
    """The server failed internally."""

    code = "internal"


_BY_CODE: dict[str, type[GatsError]] = {
    cls.code: cls
    for cls in (
        BadRequest,
        InvalidArgument,
        InvalidAction,
        UnknownSession,
        NeedsReset,
        PayloadTooLarge,
        TooManySessions,
        Unsupported,
        Overloaded,
        ModelMismatch,
        ServerError,
    )
}


def from_body(body: object) -> GatsError:
    """Turns a server error body ``{code, message}`` into the matching exception."""
    if isinstance(body, dict):
        code = str(body.get("code", "internal"))
        message = str(body.get("message", ""))
        return _BY_CODE.get(code, GatsError)(f"{code}: {message}", code)
    return ServerError(f"malformed error reply: {body!r}")
