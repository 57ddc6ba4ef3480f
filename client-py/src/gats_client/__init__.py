"""gats_client: Gymnasium environments served by a gats server over Zenoh.

``import gats_client`` registers ``gats/RealPong-v0``, ``gats/DreamPong-v0`` (single env, and
a vector entry point for ``gymnasium.make_vec``) and ``gats/PairedPong-v0``. Without the
import, ``gymnasium.make("gats_client:gats/RealPong-v0")`` imports it for you.
"""

from __future__ import annotations

import gymnasium as gym

from .connection import Connection
from .env import DreamPongEnv, PairedPongEnv, RealPongEnv
from .errors import (
    BadRequest,
    EventsMissed,
    GatsError,
    InvalidAction,
    InvalidArgument,
    ModelMismatch,
    NeedsReset,
    Overloaded,
    PayloadTooLarge,
    ProtocolVersionMismatch,
    RequestTimeout,
    ServerError,
    ServerGone,
    ServerUnreachable,
    TooManySessions,
    UnknownSession,
    Unsupported,
)
from .events import EventStream
from .protocol import DEFAULT_ENDPOINT, PROTOCOL_VERSION
from .vector import DreamPongVectorEnv, RealPongVectorEnv

__all__ = [
    "DEFAULT_ENDPOINT",
    "PROTOCOL_VERSION",
    "BadRequest",
    "Connection",
    "DreamPongEnv",
    "DreamPongVectorEnv",
    "EventStream",
    "EventsMissed",
    "GatsError",
    "InvalidAction",
    "InvalidArgument",
    "ModelMismatch",
    "NeedsReset",
    "Overloaded",
    "PairedPongEnv",
    "PayloadTooLarge",
    "ProtocolVersionMismatch",
    "RealPongEnv",
    "RealPongVectorEnv",
    "RequestTimeout",
    "ServerError",
    "ServerGone",
    "ServerUnreachable",
    "TooManySessions",
    "UnknownSession",
    "Unsupported",
]

if "gats/RealPong-v0" not in gym.registry:
    gym.register(
        id="gats/RealPong-v0",
        entry_point="gats_client.env:RealPongEnv",
        vector_entry_point="gats_client.vector:RealPongVectorEnv",
    )

if "gats/DreamPong-v0" not in gym.registry:
    gym.register(
        id="gats/DreamPong-v0",
        entry_point="gats_client.env:DreamPongEnv",
        vector_entry_point="gats_client.vector:DreamPongVectorEnv",
    )
if "gats/PairedPong-v0" not in gym.registry:
    gym.register(id="gats/PairedPong-v0", entry_point="gats_client.env:PairedPongEnv")
