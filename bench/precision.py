"""The served model in f32 against bf16 (``gats-serve --precision``), side by side:

32-env vector dream frames/s and plan latency at depth 2 and 3 from a client, one release
server at a time (started and stopped here), rounds alternating which precision goes
first; medians. bf16 needs a CPU with AMX tiles (the server refuses to start without).

    .venv/bin/python bench/precision.py [--server target/release/gats-serve] [--rounds 4]

Prints ``ROW <name> <f32> <bf16> <bf16 speed / f32 speed>``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
from servers import free_port, start

import gats_client


def measure(server: str, precision: str, seed: int, steps: int) -> tuple[float, float, float]:
    """(vector-32 frames/s, depth-2 plan ms, depth-3 plan ms) against a fresh server."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    srv = start(server, "--listen", endpoint, "--precision", precision)
    try:
        vec = gym.make_vec("gats/DreamPong-v0", num_envs=32, endpoint=endpoint, namespace="bench")
        vec.reset(seed=seed)
        for _ in range(2):
            vec.step(vec.action_space.sample())
        t = time.perf_counter()
        for _ in range(steps):
            vec.step(vec.action_space.sample())
        fps = 32 * steps / (time.perf_counter() - t)
        single = gats_client.DreamPongEnv(endpoint=endpoint, namespace="bench")
        obs, _ = single.reset(seed=seed)
        plan_ms = []
        for depth in (2, 3):
            single.conn.plan(obs, depth=depth)
            times = []
            for _ in range(5):
                t = time.perf_counter()
                single.conn.plan(obs, depth=depth)
                times.append((time.perf_counter() - t) * 1e3)
            plan_ms.append(statistics.median(times))
        single.close()
        vec.close()
        return fps, plan_ms[0], plan_ms[1]
    finally:
        srv.terminate()
        srv.wait()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="target/release/gats-serve")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--steps", type=int, default=8)
    args = p.parse_args()
    results: dict[str, list[tuple[float, float, float]]] = {"f32": [], "bf16": []}
    for r in range(args.rounds):
        for precision in ("f32", "bf16") if r % 2 == 0 else ("bf16", "f32"):
            m = measure(args.server, precision, r, args.steps)
            results[precision].append(m)
            print(f"# round {r} {precision}: {m[0]:.0f} frames/s, plans {m[1]:.1f} / {m[2]:.1f} ms")
    med = {k: [statistics.median(x[i] for x in v) for i in range(3)] for k, v in results.items()}
    f, b = med["f32"], med["bf16"]
    print(f"ROW dream_vector32_frames_per_s {f[0]:.0f} {b[0]:.0f} {b[0] / f[0]:.2f}")
    print(f"ROW plan_depth2_ms {f[1]:.1f} {b[1]:.1f} {f[1] / b[1]:.2f}")
    print(f"ROW plan_depth3_ms {f[2]:.1f} {b[2]:.1f} {f[2] / b[2]:.2f}")


if __name__ == "__main__":
    main()
