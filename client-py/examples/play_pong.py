"""Plays one full episode of real Pong served by gats-serve, through Gymnasium.

python client-py/examples/play_pong.py [--endpoint tcp/127.0.0.1:7447] [--gif out.gif]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import gats_client  # noqa: F401  (registers gats/RealPong-v0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--endpoint", default=None, help="default: $GATS_ENDPOINT or tcp/127.0.0.1:7447")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gif", type=Path, default=None, help="write the first --gif-frames frames here")
    p.add_argument("--gif-frames", type=int, default=400)
    args = p.parse_args()

    env = gym.make("gats/RealPong-v0", render_mode="rgb_array", endpoint=args.endpoint)
    print("action meanings:", env.unwrapped.get_action_meanings())
    env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    frames = []
    total, steps, done = 0.0, 0, False
    start = time.perf_counter()
    while not done:
        _, reward, terminated, truncated, _ = env.step(int(rng.integers(env.action_space.n)))
        total += float(reward)
        steps += 1
        done = terminated or truncated
        if args.gif is not None and steps <= args.gif_frames and steps % 2 == 0:
            frames.append(env.render())
    secs = time.perf_counter() - start
    print(f"episode over: {steps} steps, return {total:+.0f}, {steps / secs:.0f} steps/s over Zenoh")
    env.close()
    if args.gif is not None and frames:
        from PIL import Image

        args.gif.parent.mkdir(parents=True, exist_ok=True)
        images = [Image.fromarray(f) for f in frames]
        images[0].save(args.gif, save_all=True, append_images=images[1:], duration=66, loop=0)
        print(f"wrote {args.gif} ({len(images)} frames)")


if __name__ == "__main__":
    main()
