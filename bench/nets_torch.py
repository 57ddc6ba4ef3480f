"""PyTorch CPU reference for `bench/nets`: the same nets, batch sizes and losses as
`server/benches/nets.rs`, printing `SAMPLE <row> <ms>` per timed repetition.

Run by `bench/nets` from its own venv (torch is never a gats dependency):
    python bench/nets_torch.py --threads 2 --reps 5 --widths 24,64 [--only unet]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

A = 6
# (out multiplier, kernel, stride, padding) of the U-Net's six encoder levels.
ENC = [(1, 4, 2, 1), (2, 4, 2, 0), (4, 4, 2, 1), (8, 4, 2, 1), (8, 3, 1, 1), (8, 3, 1, 1)]


def groups(c: int) -> int:
    return next(g for g in (8, 4, 2, 1) if c % g == 0)


class QNet(nn.Module):
    def __init__(self, frames: int = 4) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(frames, 32, 8, 4)
        self.c2 = nn.Conv2d(32, 64, 4, 2)
        self.c3 = nn.Conv2d(64, 64, 3, 1)
        self.fc = nn.Linear(64 * 7 * 7, 512)
        self.out = nn.Linear(512, A)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.c3(torch.relu(self.c2(torch.relu(self.c1(x))))))
        return self.out(torch.relu(self.fc(x.flatten(1))))


class Gdm(nn.Module):
    def __init__(self, ngf: int, frames: int = 4) -> None:
        super().__init__()
        self.down = nn.ModuleList()
        self.dnorm = nn.ModuleList()
        inp = frames + 1
        for i, (m, k, s, p) in enumerate(ENC):
            out = ngf * m
            self.down.append(nn.Conv2d(inp, out, k, s, p))
            self.dnorm.append(nn.GroupNorm(groups(out), out) if i > 0 else nn.Identity())
            inp = out
        self.up = nn.ModuleList()
        self.unorm = nn.ModuleList()
        prev = ngf * ENC[5][0]
        for j in range(6):
            level = 5 - j
            _, k, s, p = ENC[level]
            skip = 0 if j == 0 else ngf * ENC[level][0]
            out = 1 if level == 0 else ngf * ENC[level - 1][0]
            self.up.append(nn.ConvTranspose2d(prev + skip + A, out, k, s, p))
            self.unorm.append(nn.GroupNorm(groups(out), out) if level > 0 else nn.Identity())
            prev = out

    def forward(self, frames: torch.Tensor, onehot: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        x = torch.cat([frames, noise], 1)
        skips = []
        for conv, norm in zip(self.down, self.dnorm, strict=True):
            x = nn.functional.leaky_relu(norm(conv(x)), 0.2)
            skips.append(x)
        for j, (conv, norm) in enumerate(zip(self.up, self.unorm, strict=True)):
            b, _, h, w = x.shape
            act = onehot.view(b, A, 1, 1).expand(b, A, h, w)
            x = torch.cat([x, act] if j == 0 else [x, skips[5 - j], act], 1)
            x = conv(x)
            x = torch.relu(norm(x)) if j < 5 else torch.tanh(x)
        return x


class Critic(nn.Module):
    def __init__(self, ndf: int, frames: int = 4) -> None:
        super().__init__()
        spec = [(1, 1), (2, 0), (4, 1), (8, 1)]
        self.convs = nn.ModuleList()
        inp = frames + 1
        for m, pad in spec:
            self.convs.append(spectral_norm(nn.Conv2d(inp, ndf * m, 4, 2, pad)))
            inp = ndf * m
        self.fc = spectral_norm(nn.Linear(inp * 25 + A, 256))
        self.out = spectral_norm(nn.Linear(256, 1))

    def forward(self, frames: torch.Tensor, nxt: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
        x = torch.cat([frames, nxt], 1)
        for c in self.convs:
            x = nn.functional.leaky_relu(c(x), 0.2)
        x = nn.functional.leaky_relu(self.fc(torch.cat([x.flatten(1), onehot], 1)), 0.2)
        return self.out(x).squeeze(1)


class RewardPredictor(nn.Module):
    def __init__(self, frames: int = 4) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(frames + 1, 32, 8, 4)
        self.c2 = nn.Conv2d(32, 64, 4, 2)
        self.c3 = nn.Conv2d(64, 128, 3, 1)
        self.fc = nn.Linear(128 * 7 * 7 + A, 512)
        self.reward = nn.Linear(512, 3)
        self.done = nn.Linear(512, 1)

    def forward(
        self, frames: torch.Tensor, nxt: torch.Tensor, onehot: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([frames, nxt], 1)
        x = torch.relu(self.c3(torch.relu(self.c2(torch.relu(self.c1(x))))))
        h = torch.relu(self.fc(torch.cat([x.flatten(1), onehot], 1)))
        return self.reward(h), self.done(h).squeeze(1)


def x(b: int, c: int) -> torch.Tensor:
    return torch.rand(b, c, 84, 84) * 2 - 1


def onehot(b: int, a: int) -> torch.Tensor:
    return nn.functional.one_hot(torch.full((b,), a), A).float()


def infer(fn: Callable[[], object]) -> Callable[[], None]:
    def run() -> None:
        with torch.no_grad():
            fn()

    return run


def bound(fn: Callable[..., Any], *args: Any) -> Callable[[], Any]:
    """``fn`` called on ``args`` (taken now, not when it runs)."""
    return lambda: fn(*args)


def mean_abs(net: nn.Module, *args: Any) -> torch.Tensor:
    return net(*args).abs().mean()


def mean(net: nn.Module, *args: Any) -> torch.Tensor:
    return net(*args).mean()


def train(model: nn.Module, loss: Callable[[], torch.Tensor]) -> Callable[[], None]:
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step() -> None:
        opt.zero_grad()
        loss().backward()
        opt.step()

    return step


def rows(widths: list[int]) -> list[tuple[str, Callable[[], None]]]:
    out: list[tuple[str, Callable[[], None]]] = []
    q = QNet()
    for b in (1, 36):
        inp = x(b, 4)
        out.append((f"dqn_fwd_b{b}", infer(bound(q, inp))))
    inp32 = x(32, 4)
    out.append(("dqn_train_b32", train(q, lambda: q(inp32).square().mean())))
    for ngf in widths:
        g = Gdm(ngf)
        for b in (1, 6, 36):
            f, z, a = x(b, 4), x(b, 1), onehot(b, 1)
            out.append((f"unet_fwd_b{b}_w{ngf}", infer(bound(g, f, a, z))))
        for b in (16, 32):
            f, z, a = x(b, 4), x(b, 1), onehot(b, 1)
            out.append((f"unet_train_b{b}_w{ngf}", train(g, bound(mean_abs, g, f, a, z))))
        c = Critic(ngf)
        f, n, a = x(16, 4), x(16, 1), onehot(16, 2)
        out.append((f"critic_train_b16_w{ngf}", train(c, bound(mean, c, f, n, a))))
    rp = RewardPredictor()
    f, n, a = x(32, 4), x(32, 1), onehot(32, 0)

    def rp_loss() -> torch.Tensor:
        r, d = rp(f, n, a)
        return r.square().mean() + d.square().mean()

    out.append(("rp_train_b32", train(rp, rp_loss)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--widths", default="24,64")
    ap.add_argument("--only", default="")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    widths = [int(w) for w in args.widths.split(",") if w]
    print(f"# torch {torch.__version__} CPU, {torch.get_num_threads()} threads, widths {widths}", flush=True)
    for name, job in rows(widths):
        if args.only not in name:
            continue
        # Warm-up: at least 3 calls and 0.2 s, as in the candle bench, so that neither side
        # times waking its thread pool or first-touching its buffers.
        start, calls = time.perf_counter(), 0
        while calls < 3 or time.perf_counter() - start < 0.2:
            job()
            calls += 1
        times = []
        for _ in range(max(1, args.reps)):
            t = time.perf_counter()
            job()
            ms = (time.perf_counter() - t) * 1e3
            times.append(ms)
            print(f"SAMPLE {name} {ms:.3f}", flush=True)
        times.sort()
        print(f"ROW {name} {times[len(times) // 2]:.2f}", flush=True)


if __name__ == "__main__":
    main()
