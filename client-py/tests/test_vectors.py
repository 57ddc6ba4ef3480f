"""The golden MessagePack vectors of schemas/vectors/: Python decodes and re-encodes
each byte-for-byte, and the client's request builders produce exactly those bytes."""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest

from gats_client import protocol

VECTORS = Path(__file__).resolve().parents[2] / "schemas" / "vectors"
FILES = sorted(VECTORS.glob("*.msgpack"))


def test_vectors_exist() -> None:
    names = {f.stem for f in FILES}
    assert {"create_request_default", "step_request", "step_reply", "batch_request", "error_body"} <= names


@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_decode_reencode_is_byte_identical(path: Path) -> None:
    raw = path.read_bytes()
    value = protocol.decode(raw)
    assert isinstance(value, dict)
    assert protocol.encode(value) == raw


def golden(name: str) -> bytes:
    return (VECTORS / f"{name}.msgpack").read_bytes()


def test_client_requests_encode_to_the_golden_bytes() -> None:
    assert protocol.encode(protocol.create_request("real")) == golden("create_request_default")
    opts = protocol.env_options(repeat_action_probability=0.0, noop_max=0, max_episode_steps=1000)
    assert protocol.encode(protocol.create_request("real", opts)) == golden("create_request_options")
    assert protocol.encode(protocol.reset_request(42)) == golden("reset_request_seed")
    assert protocol.encode(protocol.reset_request()) == golden("reset_request_empty")
    assert protocol.encode(protocol.step_request(3)) == golden("step_request")
    ops = [protocol.batch_op(1, action=2), protocol.batch_op(2, reset=True, seed=7)]
    assert protocol.encode({"ops": ops}) == golden("batch_request")


def test_replies_decode_to_arrays() -> None:
    step = protocol.decode(golden("step_reply"))
    obs = protocol.to_array(step["obs"])
    assert obs.shape == (4, 2, 3) and obs.dtype.name == "uint8"
    assert obs.flags.writeable
    assert int(obs[0, 0, 1]) == 37
    assert step["truncated"] is True and step["info"]["episode_return"] == -3.0


def test_unknown_option_names_fail_on_the_client() -> None:
    with pytest.raises(TypeError, match="repeat_action_probabilty"):
        protocol.env_options(repeat_action_probabilty=0.0)


def test_error_bodies_map_to_exception_classes() -> None:
    from gats_client import errors

    body = msgpack.unpackb(golden("error_body"))
    e = errors.from_body(body)
    assert isinstance(e, errors.InvalidAction) and "Discrete(6)" in str(e)
    assert isinstance(errors.from_body({"code": "unknown_env", "message": "x"}), errors.UnknownSession)
