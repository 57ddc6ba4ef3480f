"""In-process env speed, side by side: the Rust env vs ale-py + Gymnasium's
AtariPreprocessing + FrameStackObservation with the same settings (ALE/Pong-v5 defaults:
sticky 0.25, noop_max 30, frameskip 4, 84x84, stack 4), random actions.

    .venv/bin/python bench/env.py [--rounds 7] [--steps 3000]

Rounds alternate between the two so that machine noise hits both alike. Prints
`ROW env_steps_per_s <rust> <python> <ratio>` (ratio = rust / python, goal >= 1.5).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import time
from pathlib import Path

import ale_py
import gymnasium as gym
import numpy as np
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation

ROOT = Path(__file__).resolve().parent.parent
gym.register_envs(ale_py)
CARGO_BENCH = ["cargo", "bench", "-q", "-p", "gats-server", "--bench", "env_steps", "--"]


def python_round(env: gym.Env[np.ndarray, int], steps: int, rng: np.random.Generator) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(6)))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


def rust_round(steps: int) -> float:
    out = subprocess.run(
        [*CARGO_BENCH, "--rounds", "1", "--steps", str(steps), "--preprocessing", "0"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return float(next(line.split()[2] for line in out.splitlines() if line.startswith("ROUND")))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--steps", type=int, default=3000)
    args = p.parse_args()
    env = FrameStackObservation(AtariPreprocessing(gym.make("ALE/Pong-v5", frameskip=1), noop_max=30), 4)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    rust_round(200)  # build and warm up outside the measurement
    rust, py = [], []
    for _ in range(args.rounds):
        rust.append(rust_round(args.steps))
        py.append(python_round(env, args.steps, rng))
    r, q = statistics.median(rust), statistics.median(py)
    print(f"# rounds={args.rounds} steps/round={args.steps}; medians in agent steps/s")
    print(f"ROW env_steps_per_s {r:.0f} {q:.0f} {r / q:.2f}")


if __name__ == "__main__":
    main()
