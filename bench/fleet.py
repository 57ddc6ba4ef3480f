"""Scale-out on this machine, in one run with the configurations interleaved by round:

- ``direct``: the client connected to one server (no router);
- ``router1``: the client connected to a Zenoh router, one server joined to it;
- ``router2``: the same router, two servers (the fleet).

For each: real and dream step latency at batch 1 (p50, p99; the real step, ~0.5 ms of
work, shows what the router hop adds), dream
frames/s of a 32-env vector env (its sub-envs spread over the servers), and depth-2
plans/s from 4 planner threads (balanced over the servers holding the model). On 2
cores two servers share the same cores: expect less than 2x.

    .venv/bin/python bench/fleet.py [--server target/release/gats-serve] [--rounds 3]

Starts everything itself (the router is Zenoh's own, in this process: router mode of the
zenoh package). Prints ``ROW <config> <metric> <value>`` lines and a table.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import threading
import time

import numpy as np
import zenoh
from servers import free_port, start

import gats_client


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def step_latencies(env: gats_client.RealPongEnv, steps: int, rng: np.random.Generator) -> list[float]:
    """Milliseconds of each of ``steps`` random steps of ``env`` (closed afterwards)."""
    env.reset(seed=0)
    lat = []
    for _ in range(steps):
        t = time.perf_counter()
        _, _, term, trunc, _ = env.step(int(rng.integers(6)))
        lat.append((time.perf_counter() - t) * 1e3)
        if term or trunc:
            env.reset()
    env.close()
    return lat


def measure(endpoint: str, servers: int, steps: int, plan_seconds: float) -> dict[str, float]:
    conn = gats_client.Connection(endpoint, "bench", timeout=30.0)
    deadline = time.monotonic() + 10
    while len(conn.servers()) < servers and time.monotonic() < deadline:
        time.sleep(0.05)
    rng = np.random.default_rng(0)
    lat = step_latencies(gats_client.DreamPongEnv(endpoint=endpoint, namespace="bench"), steps, rng)
    real_lat = step_latencies(gats_client.RealPongEnv(endpoint=endpoint, namespace="bench"), steps, rng)
    vec = gats_client.DreamPongVectorEnv(32, endpoint=endpoint, namespace="bench")
    spread = len({vec.conn.owner(e) for e in vec.env_ids})
    vec.reset(seed=1)
    n = max(5, steps // 8)
    t = time.perf_counter()
    for _ in range(n):
        vec.step(vec.action_space.sample())
    fps = 32 * n / (time.perf_counter() - t)
    obs = np.zeros((4, 84, 84), dtype=np.uint8)
    done = [0] * 4
    stop = time.monotonic() + plan_seconds

    def planner(i: int) -> None:
        while time.monotonic() < stop:
            conn.plan(obs, depth=2)
            done[i] += 1

    threads = [threading.Thread(target=planner, args=(i,)) for i in range(4)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    plans = sum(done) / (time.perf_counter() - t)
    vec.close()
    return {
        "real_p50_ms": pct(real_lat, 0.5),
        "real_p99_ms": pct(real_lat, 0.99),
        "dream_p50_ms": pct(lat, 0.5),
        "dream_p99_ms": pct(lat, 0.99),
        "vector32_frames_per_s": fps,
        "plans_depth2_per_s": plans,
        "servers_holding_the_vector_env": float(spread),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default=os.environ.get("GATS_SERVE", "target/release/gats-serve"))
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--plan-seconds", type=float, default=5.0)
    args = p.parse_args()
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = {
        "mode": "router",
        "listen": {"endpoints": [router_ep]},
        "scouting": {"multicast": {"enabled": False}},
    }
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    direct_ep = f"tcp/127.0.0.1:{free_port()}"
    # The direct server listens itself; the fleet's servers reach clients through the router.
    a = start(args.server, "--listen", direct_ep, "--connect", router_ep)
    b: subprocess.Popen[str] | None = None
    results: dict[str, list[dict[str, float]]] = {"direct": [], "router1": [], "router2": []}
    try:
        for r in range(args.rounds):
            results["direct"].append(measure(direct_ep, 1, args.steps, args.plan_seconds))
            results["router1"].append(measure(router_ep, 1, args.steps, args.plan_seconds))
            b = start(args.server, "--connect", router_ep)
            results["router2"].append(measure(router_ep, 2, args.steps, args.plan_seconds))
            b.terminate()
            b.wait(timeout=10)
            b = None
            print(f"# round {r + 1}/{args.rounds} done", flush=True)
    finally:
        for proc in (a, b):
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=10)
        router.close()  # type: ignore[no-untyped-call]
    metrics = list(results["direct"][0])
    print(f"# {os.cpu_count()} cores, {args.rounds} rounds (medians), model: the server's default")
    print("| metric | " + " | ".join(results) + " |")
    print("|---|" + "---|" * len(results))
    for m in metrics:
        meds = {c: statistics.median(x[m] for x in rs) for c, rs in results.items()}
        print(f"| {m} | " + " | ".join(f"{v:.2f}" for v in meds.values()) + " |")
        for c, v in meds.items():
            print(f"ROW {c} {m} {v:.3f}")


if __name__ == "__main__":
    main()
