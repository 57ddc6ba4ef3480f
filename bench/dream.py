"""The served model's speed as a client sees it, in one run with rounds interleaved:

- dream step latency at batch 1 (``gats/DreamPong-v0``), p50 and p99 (goal <= 5 ms);
- dream frames/s with the vector env (one batched request, one batched model call per
  step) at 8, 16 and 32 envs (goal >= 1000 frames/s);
- dream frames/s of 32 independent batch-1 clients stepping at once, one thread each
  (the server's model worker batches what is in flight), beside the 32-env vector env
  (goal: >= 80 % of it);
- plan latency of the full tree at depth 1, 2, 3, client round trip and server time
  (goal: depth 2 <= 20 ms), after two untimed plans per depth and round.

    .venv/bin/python bench/dream.py --endpoint tcp/127.0.0.1:7447 [--rounds 3] [--steps 200]

Needs a running release server with a model (``bench/run`` starts one) that lets one
client hold 89 sessions (``--max-sessions 128 --max-sessions-per-client 128``). Prints
``ROW <name> <value> <goal> <value/goal>`` lines (ms rows: below 1 meets the goal;
frames/s rows: above 1 does).
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import gymnasium as gym
import numpy as np

import gats_client


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--endpoint", default=None)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--plan-reps", type=int, default=5)
    args = p.parse_args()
    kw = {"endpoint": args.endpoint} if args.endpoint else {}
    single = gats_client.DreamPongEnv(**kw)
    vecs = {n: gym.make_vec("gats/DreamPong-v0", num_envs=n, **kw) for n in (8, 16, 32)}
    clients = [gats_client.DreamPongEnv(**kw) for _ in range(32)]
    lat: list[float] = []
    fps: dict[int, list[float]] = {n: [] for n in vecs}
    clients_fps: list[float] = []
    plan_rt: dict[int, list[float]] = {d: [] for d in (1, 2, 3)}
    plan_srv: dict[int, list[float]] = {d: [] for d in (1, 2, 3)}
    first: dict[int, list[float]] = {d: [] for d in (1, 2, 3)}
    rng = np.random.default_rng(0)
    obs, _ = single.reset(seed=0)
    for r in range(args.rounds):
        single.reset(seed=r)
        for _ in range(args.steps):
            t = time.perf_counter()
            _, _, term, trunc, _ = single.step(int(rng.integers(6)))
            lat.append((time.perf_counter() - t) * 1e3)
            if term or trunc:
                single.reset()
        for n, v in vecs.items():
            v.reset(seed=r)
            # Two steps untimed after the reset (whose sessions' spare emulators the server
            # remakes in the background, ~70 ms of CPU each), then about a second of steps:
            # what is measured is stepping, as model_speed's rows are.
            for _ in range(2):
                v.step(v.action_space.sample())
            steps = max(20, 4 * args.steps // n)
            t = time.perf_counter()
            for _ in range(steps):
                v.step(v.action_space.sample())
            fps[n].append(n * steps / (time.perf_counter() - t))
        clients_fps.append(step_together(clients, max(20, 4 * args.steps // 32), r))
        for d in plan_rt:
            # Two plans untimed (their time kept apart): the first plans after the dream
            # steps above refill the caches with the plan's weights and its threads' buffers
            # (a fresh server's first depth-2 plans: 154, 51, 31, 26, 22 ms, then 19 ms
            # from the sixth on); what is measured is planning in a loop, as an agent does.
            for _ in range(2):
                first[d].append(float(single.conn.plan(obs, depth=d)["time_ms"]))
            for _ in range(args.plan_reps):
                t = time.perf_counter()
                reply = single.conn.plan(obs, depth=d)
                plan_rt[d].append((time.perf_counter() - t) * 1e3)
                plan_srv[d].append(float(reply["time_ms"]))
    print(f"# rounds {args.rounds}, model {single.conn.server_info['model']['path']}")
    print(f"ROW dream_step_p50_ms {pct(lat, 0.5):.2f} 5 {pct(lat, 0.5) / 5:.2f}")
    print(f"ROW dream_step_p99_ms {pct(lat, 0.99):.2f} 5 {pct(lat, 0.99) / 5:.2f}")
    for n, xs in fps.items():
        m = statistics.median(xs)
        print(f"ROW dream_vector{n}_frames_per_s {m:.0f} 1000 {m / 1000:.2f}")
    together, vec32 = statistics.median(clients_fps), statistics.median(fps[32])
    print(f"ROW dream_clients32_frames_per_s {together:.0f} {0.8 * vec32:.0f} {together / (0.8 * vec32):.2f}")
    for d in plan_rt:
        goal = 20.0 if d == 2 else float("nan")
        rt, srv = statistics.median(plan_rt[d]), statistics.median(plan_srv[d])
        print(f"ROW plan_depth{d}_ms {rt:.1f} {goal:g} {rt / goal:.2f}")
        warm = ", ".join(f"{x:.1f}" for x in first[d])
        print(f"# plan depth {d}: server time {srv:.1f} ms; the untimed plans' server times {warm} ms")
    single.close()
    for v in vecs.values():
        v.close()
    for c in clients:
        c.close()


def step_together(clients: list[gats_client.DreamPongEnv], steps: int, seed: int) -> float:
    """Frames/s of every client stepping `steps` times at once, each on its own thread."""
    for i, c in enumerate(clients):
        c.reset(seed=seed * 100 + i)
        for _ in range(2):  # untimed, as the vector rows' first steps after a reset
            c.step(0)
    start = threading.Barrier(len(clients) + 1)

    def run(c: gats_client.DreamPongEnv, i: int) -> None:
        rng = np.random.default_rng(i)
        start.wait()
        for _ in range(steps):
            _, _, term, trunc, _ = c.step(int(rng.integers(6)))
            if term or trunc:
                c.reset()

    threads = [threading.Thread(target=run, args=(c, i)) for i, c in enumerate(clients)]
    for th in threads:
        th.start()
    start.wait()
    t = time.perf_counter()
    for th in threads:
        th.join()
    return len(clients) * steps / (time.perf_counter() - t)


if __name__ == "__main__":
    main()
