"""Fixtures that run a real `gats-serve` on a free 127.0.0.1 port for each test module."""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

ROOT = Path(__file__).resolve().parent.parent


def server_binary() -> Path:
    explicit = os.environ.get("GATS_SERVE_BIN")
    if explicit:
        return Path(explicit)
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "gats-serve"
        if p.exists():
            return p
    pytest.exit("gats-serve is not built: run `cargo build -p gats-server` (scripts/test does)", 2)


_PORTS = itertools.count((os.getpid() * 7919) % 12_000)


def free_port() -> int:
    """A loopback port free now, below the kernel's ephemeral range (32768 and up on Linux).

    A port from `bind(0)` can be handed to some outgoing connection before the server binds
    it; these never are. Each call in a process takes the next port of a range its pid picks.
    """
    for _ in range(12_000):
        port = 20_000 + next(_PORTS) % 12_000
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free loopback port in 20000..32000")


def listening_session(mode: str) -> tuple[zenoh.Session, str]:
    """A Zenoh session in ``mode`` (``router`` or ``peer``) listening on a free loopback
    endpoint, multicast scouting off, and that endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = {
        "mode": mode,
        "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
    }
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config))), endpoint


@dataclass
class Server:
    endpoint: str
    namespace: str
    proc: subprocess.Popen[str]
    stderr: list[str]
    #: What the server printed before it was ready (the viewer's URL, for one).
    banner: list[str]

    def alive(self) -> bool:
        return self.proc.poll() is None


def start_server(*extra: str, namespace: str = "test", endpoint: str | None = None) -> Server:
    """A `gats-serve` on `endpoint`, or on a free loopback port (tried on three in turn)."""
    if endpoint is not None:
        return _start_server(extra, namespace, endpoint)
    for _ in range(2):
        try:
            return _start_server(extra, namespace, f"tcp/127.0.0.1:{free_port()}")
        except RuntimeError:
            pass  # most likely the port was taken before the server bound it
    return _start_server(extra, namespace, f"tcp/127.0.0.1:{free_port()}")


def _start_server(extra: tuple[str, ...], namespace: str, endpoint: str) -> Server:
    proc = subprocess.Popen(
        [str(server_binary()), "--listen", endpoint, "--namespace", namespace, *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert proc.stdout is not None and proc.stderr is not None
    stderr: list[str] = []
    threading.Thread(target=lambda: stderr.extend(proc.stderr or []), daemon=True).start()
    deadline = time.monotonic() + 30
    banner: list[str] = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        banner.append(line.strip())
        if line.startswith("gats-serve ready"):
            threading.Thread(target=lambda: [None for _ in proc.stdout or []], daemon=True).start()
            return Server(endpoint, namespace, proc, stderr, banner)
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"gats-serve did not start: {''.join(stderr)}")


def freeze(server: Server) -> None:
    """SIGSTOP ``server`` and wait (at most 2 s) until every one of its threads is stopped.

    The kill returns before the stop takes hold: on a loaded VM a server thread already
    running on the other core has been seen to answer a request sent 2 ms after it."""
    pid = server.proc.pid
    os.kill(pid, signal.SIGSTOP)
    tasks = Path(f"/proc/{pid}/task")
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline:
        states = []
        for t in tasks.iterdir():
            try:
                stat = (t / "stat").read_text()
            except FileNotFoundError:  # a thread that has just exited
                continue
            # The state is the field after the parenthesised command name (it may hold spaces).
            states.append(stat.rsplit(")", 1)[1].split()[0])
        if all(state in ("T", "t") for state in states):
            return
        time.sleep(0.001)
    raise AssertionError(f"gats-serve (pid {pid}) did not stop within 2 s of SIGSTOP")


def stop_server(server: Server) -> None:
    server.proc.terminate()
    try:
        server.proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        server.proc.kill()
        server.proc.wait()


@pytest.fixture(scope="module")
def server() -> Iterator[Server]:
    s = start_server()
    yield s
    stop_server(s)
    # Graceful shutdown on SIGTERM exits 0.
    assert s.proc.returncode == 0, "".join(s.stderr)


@pytest.fixture(scope="module")
def env_kwargs(server: Server) -> dict[str, Any]:
    return {"endpoint": server.endpoint, "namespace": server.namespace}


def shows_ball(frame: np.ndarray) -> bool:
    """The server's ball detector: a pixel between the paddles, below the score and
    above the bottom wall, more than 20 levels off the background (87)."""
    play = frame[14:77, 11:73].astype(np.int16)
    return bool((np.abs(play - 87) > 20).any())
