"""Plays a paired session (real Pong and the served model's dream, same actions) and
writes what a person wants to see: a GIF and a PNG strip of real | dream | difference,
and a CSV of the per-step error.

python client-py/examples/paired_pictures.py [--steps 200] [--resync 8] [--out demo-out]

The dream restarts from the real frames every --resync steps (0: never), as SimPLe's
side-by-side player does; the agent is the server's planner (--depth, 0 = its Q values)
with ε-greedy noise.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np

import gats_client


def tile(real: np.ndarray, dream: np.ndarray, scale: int, axis: int = 1) -> np.ndarray:
    """One RGB panel: real, dream, 3x|difference| (red), side by side (axis 1) or stacked
    (axis 0), upscaled by ``scale``."""
    diff = np.clip(3 * np.abs(real.astype(np.int16) - dream.astype(np.int16)), 0, 255).astype(np.uint8)
    gray = [np.repeat(x[..., None], 3, axis=2) for x in (real, dream)]
    red = np.zeros((*diff.shape, 3), np.uint8)
    red[..., 0] = diff
    sep = np.full((2, real.shape[1], 3) if axis == 0 else (real.shape[0], 2, 3), 255, np.uint8)
    panel = np.concatenate([gray[0], sep, gray[1], sep, red], axis=axis)
    return np.kron(panel, np.ones((scale, scale, 1), np.uint8))


def nan_if_none(x: float | None) -> float:
    return float("nan") if x is None else float(x)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--endpoint", default=None, help="default: $GATS_ENDPOINT or tcp/127.0.0.1:7447")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--resync", type=int, default=8)
    p.add_argument("--depth", type=int, default=0, help="planning depth of the agent")
    p.add_argument("--epsilon", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--strip", type=int, default=16, help="steps shown in the PNG strip")
    p.add_argument("--out", type=Path, default=Path("demo-out"))
    args = p.parse_args()
    from PIL import Image

    env = gats_client.PairedPongEnv(endpoint=args.endpoint)
    obs, _ = env.reset(seed=args.seed)
    rng = np.random.default_rng(args.seed)
    rows: list[dict[str, float]] = []
    panels: list[np.ndarray] = []
    strip: list[np.ndarray] = []
    start = time.perf_counter()
    for t in range(args.steps):
        if args.resync and t > 0 and t % args.resync == 0:
            env.resync()
        if rng.random() < args.epsilon:
            action = int(rng.integers(env.action_space.n))
        else:
            action = int(env.plan(depth=args.depth)["action"])
        obs, reward, terminated, truncated, info = env.step(action)
        real, dream = obs[-1], info["dream_obs"][-1]
        rows.append(
            {
                "step": t + 1,
                "since_sync": info["steps_since_sync"],
                "l1": info["l1"],
                "psnr": info["psnr"],
                "reward": float(reward),
                "dream_reward": info["dream_reward"],
                "reward_agree": int(info["reward_agree"]),
                # Object-level: NaN where undefined (no ball in one of the frames).
                "ball_px": nan_if_none(info["ball_px"]),
                "copy_ball_px": nan_if_none(info["copy_ball_px"]),
                "player_px": nan_if_none(info["player_px"]),
                "copy_player_px": nan_if_none(info["copy_player_px"]),
            }
        )
        panels.append(tile(real, dream, 2))
        if len(strip) < args.strip:
            strip.append(tile(real, dream, 1, axis=0))  # one column per step
        if terminated or truncated:
            obs, _ = env.reset()
    secs = time.perf_counter() - start
    env.close()

    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "paired.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    images = [Image.fromarray(x) for x in panels]
    images[0].save(args.out / "paired.gif", save_all=True, append_images=images[1:], duration=66, loop=0)
    # The strip: steps left to right, each a column of real / dream / difference.
    sep = np.full((strip[0].shape[0], 1, 3), 255, np.uint8)
    cols = [c for col in strip for c in (col, sep)]
    Image.fromarray(np.concatenate(cols, axis=1)).save(args.out / "paired.png")
    print(f"{len(rows)} paired steps in {secs:.1f} s; wrote {args.out}/paired.gif, paired.png, paired.csv")
    summaries = [
        ("psnr", "mean PSNR (dB)"),
        ("ball_px", "median ball error (px)"),
        ("copy_ball_px", "copying's"),
    ]
    for key, how in summaries:
        by_k: dict[int, list[float]] = {}
        for r in rows:
            by_k.setdefault(int(r["since_sync"]), []).append(r[key])
        stat = np.nanmean if key == "psnr" else np.nanmedian
        print(f"{how} by steps since sync:", {k: round(float(stat(v)), 1) for k, v in sorted(by_k.items())})
    agree = np.mean([r["reward_agree"] for r in rows])
    print(f"reward agreement {agree:.3f}")


if __name__ == "__main__":
    main()
