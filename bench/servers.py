"""Release servers for the benchmarks: a free loopback port, and a ``gats-serve`` started
in namespace ``bench`` that is serving when this returns."""

from __future__ import annotations

import socket
import subprocess
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(binary: str, *args: str) -> subprocess.Popen[str]:
    """``binary`` with ``args`` in namespace ``bench``, once it says it serves; its later
    output is read (and dropped) so that it never blocks on it."""
    p = subprocess.Popen(
        [binary, "--namespace", "bench", "--max-sessions-per-client", "64", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
    )
    assert p.stdout is not None
    line = p.stdout.readline()
    if not line.startswith("gats-serve ready"):
        p.kill()
        raise SystemExit(f"gats-serve did not start: {line!r}")
    threading.Thread(target=lambda: [None for _ in p.stdout or []], daemon=True).start()
    return p
