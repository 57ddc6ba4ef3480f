"""The network's cost to a Gymnasium user, side by side in one run:

- in-process ``ALE/Pong-v5`` + AtariPreprocessing + FrameStackObservation (one env);
- ``gats/RealPong-v0`` over Zenoh, one env stepped sequentially (latency p50/p99);
- the gats vector env with 8 and 16 sub-envs (one batched query per step), and the
  16-env one with ``newest_frame=False`` (replies carry whole stacks, not each sub-env's
  newest frame) beside it;
- the same single env and 16-env vector env with ``stream=True`` (steps published and
  answered on the session's event stream), each beside its query-stepped twin;
- EnvPool 1.2.5 in-process, 16 Pong-v5 envs on 2 threads: the fastest engine a user would
  pick instead (a reference row, skipped with a note where ``envpool`` is not installed:
  ``pip install envpool==1.2.5``).

    .venv/bin/python bench/client.py --endpoint tcp/127.0.0.1:7447 [--rounds 5] [--steps 1500]

Needs a running release server that lets one client hold the 58 sessions this opens at
once (``bench/run`` starts one with ``--max-sessions-per-client 128``; the default is 32).
Rounds are interleaved.
Prints ``ROW <name> <value> <in-process value> <ratio>`` lines; for throughput the
ratio is gats / in-process (goal >= 1.0 for the vector env); the ratios of the
whole-stacks and EnvPool rows are medians of the rounds' ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import ale_py
import gymnasium as gym
import numpy as np
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation
from servers import single_round, vector_round

import gats_client

gym.register_envs(ale_py)

# Sessions open at once: the single env, the 8- and 16-env vector envs, the 16-env one
# answered whole stacks and the streamed pair.
SESSIONS = 1 + 8 + 16 + 16 + 1 + 16


def envpool_round(pool: Any, steps: int, rng: np.random.Generator) -> float:
    """Agent steps/s of an EnvPool vector env (random actions)."""
    n = pool.spec.config.num_envs
    t = time.perf_counter()
    for _ in range(steps // n):
        pool.step(rng.integers(0, 6, size=n))
    return (steps // n) * n / (time.perf_counter() - t)


def make_envpool() -> Any:
    try:
        import envpool  # type: ignore[import-not-found]
    except ImportError:
        print("# envpool not installed (pip install envpool==1.2.5): no reference row")
        return None
    pool = envpool.make("Pong-v5", env_type="gymnasium", num_envs=16, batch_size=16, num_threads=2)
    pool.reset()
    return pool


def per_round(a: list[float], b: list[float]) -> float:
    """The median over rounds of a / b, each round's pair measured minutes closer than
    the medians of the two sides are."""
    return statistics.median(x / y for x, y in zip(a, b, strict=True))


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--endpoint", default=None)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=1500)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    local = FrameStackObservation(AtariPreprocessing(gym.make("ALE/Pong-v5", frameskip=1), noop_max=30), 4)
    local.reset(seed=0)
    remote = gats_client.RealPongEnv(endpoint=args.endpoint)
    cap = remote.conn.server_info["max_sessions_per_client"]
    if cap < SESSIONS:
        raise SystemExit(
            f"this bench holds {SESSIONS} sessions at once and the server allows a client {cap}: "
            f"start it with --max-sessions {SESSIONS} --max-sessions-per-client {SESSIONS} (or use bench/run)"
        )
    remote.reset(seed=0)
    vecs = {n: gats_client.RealPongVectorEnv(n, endpoint=args.endpoint) for n in (8, 16)}
    stacks = gats_client.RealPongVectorEnv(16, endpoint=args.endpoint, newest_frame=False)
    for v in (*vecs.values(), stacks):
        v.reset(seed=0)
    stacks_rate: list[float] = []
    streamed = gats_client.RealPongEnv(endpoint=args.endpoint, stream=True)
    streamed.reset(seed=0)
    svec = gats_client.RealPongVectorEnv(16, endpoint=args.endpoint, stream=True)
    svec.reset(seed=0)
    stream_lat: list[float] = []
    stream_rate: list[float] = []
    svec_rate: list[float] = []
    pool = make_envpool()
    pool_rate: list[float] = []
    single_round(remote, 100, rng)  # warm-up
    local_lat: list[float] = []
    remote_lat: list[float] = []
    local_rate, remote_rate = [], []
    vec_rate: dict[int, list[float]] = {n: [] for n in vecs}
    for _ in range(args.rounds):
        lat = single_round(local, args.steps, rng)
        local_lat += lat
        local_rate.append(len(lat) / sum(lat))
        lat = single_round(remote, args.steps, rng)
        remote_lat += lat
        remote_rate.append(len(lat) / sum(lat))
        for n, v in vecs.items():
            vec_rate[n].append(vector_round(v, args.steps * 2, rng))
        stacks_rate.append(vector_round(stacks, args.steps * 2, rng))
        lat = single_round(streamed, args.steps, rng)
        stream_lat += lat
        stream_rate.append(len(lat) / sum(lat))
        svec_rate.append(vector_round(svec, args.steps * 2, rng))
        if pool is not None:
            pool_rate.append(envpool_round(pool, args.steps * 2, rng))
    base = statistics.median(local_rate)
    print(f"# rounds={args.rounds}; latency in ms per step, throughput in agent steps/s (medians)")
    print(
        f"ROW step_latency_p50_ms {pct(remote_lat, 0.5) * 1e3:.3f} {pct(local_lat, 0.5) * 1e3:.3f} "
        f"{pct(remote_lat, 0.5) / pct(local_lat, 0.5):.2f}"
    )
    print(
        f"ROW step_latency_p99_ms {pct(remote_lat, 0.99) * 1e3:.3f} {pct(local_lat, 0.99) * 1e3:.3f} "
        f"{pct(remote_lat, 0.99) / pct(local_lat, 0.99):.2f}"
    )
    r = statistics.median(remote_rate)
    print(f"ROW sequential_steps_per_s {r:.0f} {base:.0f} {r / base:.2f}")
    for n, rates in vec_rate.items():
        m = statistics.median(rates)
        print(f"ROW vector{n}_steps_per_s {m:.0f} {base:.0f} {m / base:.2f}")
    s50, q50 = pct(stream_lat, 0.5), pct(remote_lat, 0.5)
    print(f"ROW streamed_vs_query_step_latency_p50_ms {s50 * 1e3:.3f} {q50 * 1e3:.3f} {s50 / q50:.2f}")
    sr = statistics.median(stream_rate)
    print(f"ROW streamed_vs_query_sequential_steps_per_s {sr:.0f} {r:.0f} {sr / r:.2f}")
    sv, qv = statistics.median(svec_rate), statistics.median(vec_rate[16])
    print(f"ROW streamed_vs_query_vector16_steps_per_s {sv:.0f} {qv:.0f} {sv / qv:.2f}")
    st, ratio = statistics.median(stacks_rate), per_round(vec_rate[16], stacks_rate)
    print(f"ROW newest_vs_stacks_vector16_steps_per_s {qv:.0f} {st:.0f} {ratio:.2f}")
    if pool_rate:
        ep, ratio = statistics.median(pool_rate), per_round(vec_rate[16], pool_rate)
        print(f"ROW vector16_vs_envpool16_steps_per_s {qv:.0f} {ep:.0f} {ratio:.2f}")
    remote.close()
    stacks.close()
    streamed.close()
    svec.close()
    for v in vecs.values():
        v.close()


if __name__ == "__main__":
    main()
