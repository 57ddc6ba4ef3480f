"""Release servers for the benchmarks: a free loopback port, a ``gats-serve`` started
in namespace ``bench`` that is serving when this returns, and the served model's speed
as a client sees it from such a server."""

from __future__ import annotations

import socket
import statistics
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import gats_client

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


def single_round(env: gym.Env[Any, Any], steps: int, rng: np.random.Generator) -> list[float]:
    """Per-step latencies (s) of ``steps`` random steps of ``env``, resetting at episode ends."""
    lat = []
    for _ in range(steps):
        t = time.perf_counter()
        _, _, term, trunc, _ = env.step(int(rng.integers(6)))
        if term or trunc:
            env.reset()
        lat.append(time.perf_counter() - t)
    return lat


def vector_round(venv: gym.vector.VectorEnv[Any, Any, Any], steps: int, rng: np.random.Generator) -> float:
    """Agent steps/s of about ``steps`` random steps of a vector env, one batch per step."""
    n = venv.num_envs
    batches = max(1, steps // n)
    t = time.perf_counter()
    for _ in range(batches):
        venv.step(rng.integers(6, size=n))
    return batches * n / (time.perf_counter() - t)


#: The parts of ``served_speed``, each a set of rows.
PARTS = ("dream", "real", "plan")


def served_speed(
    server: str, args: list[str], seed: int, steps: int, parts: tuple[str, ...] = PARTS
) -> dict[str, float]:
    """Against a fresh ``server`` started with ``args``, the ``parts`` asked for: ``dream``,
    vector dream frames/s at 8 and 32 envs (``steps`` steps each after two warm-up steps);
    ``real``, the 16-env real vector env's agent steps/s (8 times ``steps`` steps) and one
    real env's step latency (the median of 20 times ``steps`` steps, ms); ``plan``,
    the median of 5 plans at depth 2 and 3 (ms). Keyed by row name (``bench/dream.py``'s
    for the dream and the plans)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    srv = start(server, "--listen", endpoint, *args)
    out: dict[str, float] = {}

    rng = np.random.default_rng(seed)

    def vector(env_id: str, n: int, n_steps: int, settle_s: float = 0.0) -> float:
        vec = gym.make_vec(env_id, num_envs=n, endpoint=endpoint, namespace="bench")
        vec.reset(seed=seed)
        time.sleep(settle_s)
        vector_round(vec, 2 * n, rng)  # warm-up
        rate = vector_round(vec, n_steps * n, rng)
        vec.close()
        return rate

    try:
        if "dream" in parts:
            for n in (8, 32):
                # Dream sessions hold an emulator each (for resyncs): the same wait as below.
                out[f"dream_vector{n}_frames_per_s"] = vector("gats/DreamPong-v0", n, steps, settle_s=1.5)
        if "real" in parts:
            # The creates took the server's spare emulators; it loads new ones (a ROM load,
            # ~0.15 s each here) on a thread of its own, which would share the cores with
            # the measured steps: wait them out.
            out["real_vector16_steps_per_s"] = vector("gats/RealPong-v0", 16, steps * 8, settle_s=3.0)
            env = gats_client.RealPongEnv(endpoint=endpoint, namespace="bench")
            env.reset(seed=seed)
            out["real_step_p50_ms"] = statistics.median(single_round(env, steps * 20, rng)) * 1e3
            env.close()
        if "plan" in parts:
            single = gats_client.DreamPongEnv(endpoint=endpoint, namespace="bench")
            obs, _ = single.reset(seed=seed)
            for depth in (2, 3):
                single.conn.plan(obs, depth=depth)
                times = []
                for _ in range(5):
                    t = time.perf_counter()
                    single.conn.plan(obs, depth=depth)
                    times.append((time.perf_counter() - t) * 1e3)
                out[f"plan_depth{depth}_ms"] = statistics.median(times)
            single.close()
        return out
    finally:
        srv.terminate()
        srv.wait()


def alternate(
    sides: dict[str, tuple[str, list[str]]], rounds: int, steps: int, parts: tuple[str, ...] = PARTS
) -> dict[str, list[dict[str, float]]]:
    """``served_speed`` of each side (a name: its binary and arguments) in ``rounds``
    rounds, which side goes first alternating; each round printed as a comment line."""
    results: dict[str, list[dict[str, float]]] = {name: [] for name in sides}
    for r in range(rounds):
        order = list(sides) if r % 2 == 0 else list(sides)[::-1]
        for name in order:
            server, args = sides[name]
            m = served_speed(server, args, r, steps, parts)
            results[name].append(m)
            print(f"# round {r} {name}: " + ", ".join(f"{k} {v:.1f}" for k, v in m.items()))
    return results


def print_ab(results: dict[str, list[dict[str, float]]]) -> None:
    """``ROW <name> <a> <b> <b speed / a speed>`` per row, medians over rounds, for the
    two sides of ``results`` (in its order)."""
    (_, a), (_, b) = results.items()
    for name in a[0]:
        ma, mb = statistics.median(r[name] for r in a), statistics.median(r[name] for r in b)
        ratio = ma / mb if name.endswith("_ms") else mb / ma
        print(f"ROW {name} {ma:.1f} {mb:.1f} {ratio:.2f}")
