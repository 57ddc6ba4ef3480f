"""The wire protocol from the client's side: keys and request bodies.

Mirrors the Rust crate ``gats-schemas`` (see ``schemas/PROTOCOL.md``). Request dicts are
built with the same field order and omissions as Rust, so that they encode to the same
bytes as the golden vectors in ``schemas/vectors/``.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

PROTOCOL_VERSION = 2
# An optional request field added within version 2 (``BatchRequest.newest_frame``); a
# server lists those it accepts in its ``info``'s ``features``.
NEWEST_FRAME = "newest_frame"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_NAMESPACE = "default"

#: Options of a real env, with the server's defaults (ale-py ``ALE/Pong-v5`` names).
ENV_OPTION_DEFAULTS: dict[str, Any] = {
    "repeat_action_probability": 0.25,
    "frameskip": 4,
    "noop_max": 30,
    "full_action_space": False,
    "max_episode_steps": None,
    "max_num_frames_per_episode": 108_000,
    "screen_size": 84,
    "stack_size": 4,
    "horizon": None,
}


class Keys:
    """Key expressions of one namespace, or of one server in it (``server``): a server's
    sessions live under ``gats/<ns>/srv/<server id>/``; ``""`` is an older server's
    unscoped keys."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE, server: str = "") -> None:
        self.namespace = namespace
        self.base = f"gats/{namespace}"
        self.prefix = f"{self.base}/srv/{server}" if server else self.base

    def server(self, server_id: str) -> Keys:
        """The same routes on server ``server_id``."""
        return Keys(self.namespace, server_id)

    def fleet_info(self) -> str:
        """``gats/<ns>/info``: every server of the namespace answers."""
        return f"{self.base}/info"

    def all_alive(self) -> str:
        """Every server's liveliness token."""
        return f"{self.base}/alive/*"

    def alive_server(self, key: str) -> str | None:
        """The server id of a liveliness token's key."""
        head = f"{self.base}/alive/"
        rest = key[len(head) :] if key.startswith(head) else ""
        return rest if rest and "/" not in rest else None

    def client_alive(self, client_id: str) -> str:
        """``gats/<ns>/client/<id>``: this process's liveliness token; a server closes the
        sessions a client's creates named once its token has been gone for the server's
        grace (``--client-grace``)."""
        return f"{self.base}/client/{client_id}"

    def any_server_env(self, env_id: int, op: str) -> str:
        """A session's key whichever server holds it (to subscribe to)."""
        return f"{self.base}/srv/*/env/{env_id}/{op}"

    def info(self) -> str:
        return f"{self.prefix}/info"

    def create(self) -> str:
        return f"{self.prefix}/env/create"

    def batch(self) -> str:
        return f"{self.prefix}/env/batch"

    def env(self, env_id: int, op: str) -> str:
        return f"{self.prefix}/env/{env_id}/{op}"

    def plan(self) -> str:
        return f"{self.prefix}/plan"


def encode(body: dict[str, Any]) -> bytes:
    """MessagePack with bytes as ``bin`` (as Rust's ``serde_bytes``)."""
    out = msgpack.packb(body, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


def decode(payload: bytes) -> Any:
    """Decodes a reply body."""
    return msgpack.unpackb(payload, raw=False)


def env_options(**kwargs: Any) -> dict[str, Any]:
    """The options dict of a create request: the given options over the defaults, in
    the schema's field order, unset optional limits omitted. Unknown names raise."""
    unknown = set(kwargs) - set(ENV_OPTION_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown env option(s): {sorted(unknown)}; known: {list(ENV_OPTION_DEFAULTS)}")
    merged = {**ENV_OPTION_DEFAULTS, **kwargs}
    out: dict[str, Any] = {}
    for name, default in ENV_OPTION_DEFAULTS.items():
        value = merged[name]
        if value is None:
            continue
        if isinstance(default, bool):
            value = bool(value)
        elif isinstance(default, float):
            value = float(value)
        elif isinstance(default, int) or default is None:
            value = int(value)
        out[name] = value
    return out


def create_request(
    kind: str, options: dict[str, Any] | None = None, client: str | None = None
) -> dict[str, Any]:
    """``client`` names who asks: the server holds at most ``max_sessions_per_client``
    sessions per id (``Connection`` sends its Zenoh session id)."""
    body: dict[str, Any] = {"kind": kind}
    if options is not None:
        body["options"] = options
    if client is not None:
        body["client"] = client
    return body


def reset_request(seed: int | None = None) -> dict[str, Any]:
    return {} if seed is None else {"seed": int(seed)}


def step_request(action: int) -> dict[str, Any]:
    return {"action": int(action)}


def batch_op(
    env_id: int, action: int | None = None, reset: bool = False, seed: int | None = None
) -> dict[str, Any]:
    """A ``BatchOp``: a ``StreamOp``'s fields after the session's id."""
    return {"env_id": int(env_id), **stream_op(action, reset, seed)}


def batch_request(ops: list[dict[str, Any]], newest_frame: bool = False) -> dict[str, Any]:
    """A ``BatchRequest`` of ``batch_op``s; ``newest_frame`` asks for step results that carry
    each session's newest frame alone."""
    body: dict[str, Any] = {"ops": ops}
    if newest_frame:
        body["newest_frame"] = True
    return body


def stream_op(action: int | None = None, reset: bool = False, seed: int | None = None) -> dict[str, Any]:
    """A ``StreamOp``: a step of ``action``, or a reset (with ``seed``)."""
    op: dict[str, Any] = {}
    if action is not None:
        op["action"] = int(action)
    if reset:
        op["reset"] = True
    if seed is not None:
        op["seed"] = int(seed)
    return op


def observation(array: npt.NDArray[np.uint8]) -> dict[str, Any]:
    """A uint8 numpy array as an ``Observation`` body."""
    a = np.ascontiguousarray(array)
    if a.dtype != np.uint8:
        raise ValueError(f"observations are uint8, got {a.dtype}")
    return {"shape": [int(s) for s in a.shape], "dtype": "uint8", "data": a.tobytes()}


def plan_request(
    obs: npt.NDArray[np.uint8] | None = None,
    env_id: int | None = None,
    depth: int = 1,
    gamma: float = 0.99,
    planner: str = "tree",
    simulations: int = 64,
    seed: int | None = None,
    actions: str = "distinct",
    model_digest: str | None = None,
) -> dict[str, Any]:
    body: dict[str, Any] = {}
    if obs is not None:
        body["obs"] = observation(obs)
    if env_id is not None:
        body["env_id"] = int(env_id)
    body.update(
        depth=int(depth),
        gamma=float(gamma),
        planner=str(planner),
        simulations=int(simulations),
        actions=str(actions),
    )
    if seed is not None:
        body["seed"] = int(seed)
    if model_digest is not None:
        body["model_digest"] = str(model_digest)
    return body


def to_array(obs: dict[str, Any]) -> npt.NDArray[np.uint8]:
    """An ``Observation`` body as a writable numpy array."""
    if obs.get("dtype") != "uint8":
        raise ValueError(f"unsupported dtype {obs.get('dtype')!r}")
    shape = tuple(int(s) for s in obs["shape"])
    return np.frombuffer(obs["data"], dtype=np.uint8).reshape(shape).copy()


def array_view(obs: dict[str, Any], shape: tuple[int, ...]) -> npt.NDArray[np.uint8]:
    """An ``Observation`` body of this ``shape`` as a read-only view of its bytes (no copy);
    ``ValueError`` if it is of another dtype or shape."""
    if obs.get("dtype") != "uint8" or tuple(int(s) for s in obs["shape"]) != shape:
        raise ValueError(
            f"expected a uint8 observation of shape {shape}, got {obs.get('dtype')!r} {obs.get('shape')}"
        )
    return np.frombuffer(obs["data"], dtype=np.uint8).reshape(shape)
