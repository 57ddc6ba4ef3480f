"""The golden MessagePack vectors of schemas/vectors/: Python decodes and re-encodes
each byte-for-byte, and the client's request builders produce exactly those bytes."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from gats_client import protocol

VECTORS = Path(__file__).resolve().parents[2] / "schemas" / "vectors"
FILES = sorted(VECTORS.glob("*.msgpack"))


def test_vectors_exist() -> None:
    names = {f.stem for f in FILES}
    assert {"create_request_default", "step_request", "step_reply", "batch_request", "error_body"} <= names


def observations(value: Any) -> Iterator[dict[str, Any]]:
    """Every ``Observation`` map inside a decoded message."""
    if isinstance(value, dict):
        if {"shape", "dtype", "data"} <= set(value):
            yield value
        for v in value.values():
            yield from observations(v)
    elif isinstance(value, list):
        for v in value:
            yield from observations(v)


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_every_message_is_a_map_and_its_frames_are_bin_of_their_shape(path: Path) -> None:
    value = protocol.decode(path.read_bytes())
    assert isinstance(value, dict) and all(isinstance(k, str) for k in value)
    for obs in observations(value):
        # Frames travel as MessagePack bin (serde_bytes), not as arrays of ints.
        assert isinstance(obs["data"], bytes)
        assert len(obs["data"]) == int(np.prod(obs["shape"])) and obs["dtype"] == "uint8"
        assert protocol.to_array(obs).shape == tuple(obs["shape"])


def golden(name: str) -> bytes:
    return (VECTORS / f"{name}.msgpack").read_bytes()


def test_client_requests_encode_to_the_golden_bytes() -> None:
    assert protocol.encode(protocol.create_request("real")) == golden("create_request_default")
    opts = protocol.env_options(repeat_action_probability=0.0, noop_max=0, max_episode_steps=1000)
    assert protocol.encode(protocol.create_request("real", opts)) == golden("create_request_options")
    client = protocol.create_request("dream", client="3f2a9c4e1b7d6a05")
    assert protocol.encode(client) == golden("create_request_client")
    assert protocol.encode(protocol.reset_request(42)) == golden("reset_request_seed")
    assert protocol.encode(protocol.reset_request()) == golden("reset_request_empty")
    assert protocol.encode(protocol.step_request(3)) == golden("step_request")
    ops = [protocol.batch_op(1, action=2), protocol.batch_op(2, reset=True, seed=7)]
    assert protocol.encode(protocol.batch_request(ops)) == golden("batch_request")
    newest = protocol.batch_request([protocol.batch_op(1, action=2)], newest_frame=True)
    assert protocol.encode(newest) == golden("batch_request_newest")


def test_replies_decode_to_arrays() -> None:
    step = protocol.decode(golden("step_reply"))
    obs = protocol.to_array(step["obs"])
    assert obs.shape == (4, 2, 3) and obs.dtype.name == "uint8"
    assert obs.flags.writeable
    assert int(obs[0, 0, 1]) == 37
    assert step["truncated"] is True and step["info"]["episode_return"] == -3.0
    # The vector envs copy each sub-env's bytes once, through a view of the expected shape.
    view = protocol.array_view(step["obs"], (4, 2, 3))
    assert np.array_equal(view, obs) and not view.flags.writeable
    with pytest.raises(ValueError, match="shape"):
        protocol.array_view(step["obs"], (4, 3, 2))


def test_unknown_option_names_fail_on_the_client() -> None:
    with pytest.raises(TypeError, match="repeat_action_probabilty"):
        protocol.env_options(repeat_action_probabilty=0.0)


def test_error_bodies_map_to_exception_classes() -> None:
    from gats_client import errors

    body = msgpack.unpackb(golden("error_body"))
    e = errors.from_body(body)
    assert isinstance(e, errors.InvalidAction) and "Discrete(6)" in str(e)
    assert isinstance(errors.from_body({"code": "unknown_env", "message": "x"}), errors.UnknownSession)
    assert isinstance(errors.from_body({"code": "overloaded", "message": "x"}), errors.Overloaded)


def test_defaults_are_the_schemas() -> None:
    # One source of truth for the defaults both sides assume: schemas/src/keys.rs.
    keys = (VECTORS.parent / "src" / "keys.rs").read_text()
    assert f'DEFAULT_ENDPOINT: &str = "{protocol.DEFAULT_ENDPOINT}"' in keys
    assert f'DEFAULT_NAMESPACE: &str = "{protocol.DEFAULT_NAMESPACE}"' in keys


def test_plan_request_encodes_to_the_golden_bytes() -> None:
    obs = protocol.to_array(protocol.decode(golden("plan_request"))["obs"])
    digest = "9e107d9d372bb6826bd81d3542a419d6"
    body = protocol.plan_request(obs, depth=2, planner="uct", simulations=20, seed=4, model_digest=digest)
    assert protocol.encode(body) == golden("plan_request")
    reply = protocol.decode(golden("plan_reply"))
    assert reply["planner"] == "tree" and reply["values"][2] == 1.0


def test_paired_info_flattens_to_the_wire_names() -> None:
    from gats_client.env import flatten_paired

    step = protocol.decode(golden("paired_step_reply"))
    nested = step["info"]["paired"]
    flat = flatten_paired(step["info"])
    assert "paired" not in flat and "objects" not in flat
    expected = (set(nested) - {"objects"}) | set(nested["objects"])
    assert expected <= set(flat)
    assert flat["dream_obs"].shape == (4, 2, 3)
    assert flat["ball_px"] == 1.5 and flat["opponent_px"] is None and flat["copy_ball_agree"] is False
    assert flat["steps_since_sync"] == 3 and flat["reward_probs"] == [0.25, 0.5, 0.25]


def test_info_reply_names_the_model_kind() -> None:
    info = protocol.decode(golden("info_reply_model"))
    assert info["model"]["kind"] == "emulator" and info["env_kinds"] == ["real", "dream", "paired"]
    assert info["model"]["precision"] == ""  # no nets: no arithmetic to name
    assert info["model"]["leaves"] == ""  # no nets: its leaves are valued 0


def test_keys_are_the_protocols() -> None:
    # The same strings as schemas/src/keys.rs's test: both clients and the server meet there.
    ns = protocol.Keys("lab")
    assert ns.all_alive() == "gats/lab/alive/*"
    assert ns.alive_server("gats/lab/alive/a1") == "a1" and ns.alive_server("gats/lab/alive/") is None
    assert ns.client_alive("c7") == "gats/lab/client/c7"
    assert ns.server("a1").client_alive("c7") == "gats/lab/client/c7"  # one token per namespace
