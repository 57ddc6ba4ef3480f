"""Transport security from Python, with the shipped deploy/zenoh/ configs: a TLS-only
`gats-serve` that admits peers by user name and password (certificates made at test time
with `trustme`). An authenticated TLS client plays; plain TCP, an untrusted CA, a wrong
password and no password are refused with `ServerUnreachable`, quickly."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import pytest
import trustme

from conftest import Server, free_port, start_server, stop_server
from gats_client import ServerUnreachable

USER, PASSWORD = "alice", "wonderland"
DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"


@dataclass
class Kit:
    """The files of a locked-down deployment and the server's port."""

    dir: Path
    port: int

    def from_template(self, name: str, address: str, replacement: str) -> Path:
        """A config shipped in deploy/zenoh/, its /etc/gats/ paths this kit's files and its
        endpoint `address` replaced."""
        text = (DEPLOY / name).read_text()
        path = self.dir / name
        path.write_text(text.replace("/etc/gats/", f"{self.dir}/").replace(address, replacement))
        return path

    def client(
        self,
        name: str,
        scheme: str = "tls",
        ca: str | None = "ca.pem",
        credentials: tuple[str, str] | None = (USER, PASSWORD),
    ) -> str:
        """A client config unlike the shipped one in one way."""
        host = "localhost" if scheme == "tls" else "127.0.0.1"
        transport: dict[str, object] = {}
        if ca is not None:
            transport["link"] = {"tls": {"root_ca_certificate": str(self.dir / ca)}}
        if credentials is not None:
            transport["auth"] = {"usrpwd": {"user": credentials[0], "password": credentials[1]}}
        config = {
            "mode": "client",
            "connect": {"endpoints": [f"{scheme}/{host}:{self.port}"]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": transport,
        }
        path = self.dir / f"{name}.json5"
        path.write_text(json.dumps(config))
        return str(path)


@pytest.fixture(scope="module")
def kit(tmp_path_factory: pytest.TempPathFactory) -> Kit:
    kit = Kit(tmp_path_factory.mktemp("tls"), free_port())
    ca = trustme.CA()
    cert = ca.issue_cert("localhost")
    ca.cert_pem.write_to_path(str(kit.dir / "ca.pem"))
    trustme.CA().cert_pem.write_to_path(str(kit.dir / "other-ca.pem"))
    cert.cert_chain_pems[0].write_to_path(str(kit.dir / "server.pem"))
    cert.private_key_pem.write_to_path(str(kit.dir / "server-key.pem"))
    (kit.dir / "users.txt").write_text(f"{USER}:{PASSWORD}\n")
    return kit


@pytest.fixture(scope="module")
def tls_server(kit: Kit) -> Iterator[Server]:
    config = kit.from_template("server-tls.json5", "0.0.0.0:7447", f"127.0.0.1:{kit.port}")
    endpoint = f"tls/127.0.0.1:{kit.port}"
    s = start_server("--zenoh-config", str(config), "--model", "copy", namespace="tls", endpoint=endpoint)
    yield s
    stop_server(s)


def test_an_authenticated_tls_client_plays(kit: Kit, tls_server: Server) -> None:
    config = kit.from_template("client-tls.json5", "gats.example.org:7447", f"localhost:{kit.port}")
    env = gym.make("gats/DreamPong-v0", namespace="tls", zenoh_config=str(config))
    obs, _ = env.reset(seed=1)
    assert obs.shape == (4, 84, 84)
    env.step(0)
    env.close()


@pytest.mark.parametrize(
    "what,options",
    [
        ("plain TCP", {"scheme": "tcp", "ca": None}),
        ("an untrusted CA", {"ca": "other-ca.pem"}),
        ("a wrong password", {"credentials": (USER, "looking-glass")}),
        ("no password", {"credentials": None}),
    ],
)
def test_other_clients_are_refused(
    kit: Kit, tls_server: Server, what: str, options: dict[str, object]
) -> None:
    config = kit.client(what.replace(" ", "-"), **options)  # type: ignore[arg-type]
    t0 = time.monotonic()
    with pytest.raises(ServerUnreachable):
        gym.make("gats/DreamPong-v0", namespace="tls", zenoh_config=config, timeout=5)
    elapsed = time.monotonic() - t0
    assert elapsed < 15, f"{what}: refused only after {elapsed:.1f} s"
    assert tls_server.alive()
