"""Does this machine slow down under a long load on every core? Times the same fixed work, block after block,
for a stretch of minutes, and prints the median block time in each fifth of the stretch.

A block is 40 forward and backward passes of a 3-layer tanh MLP (96-256-256-2) on a batch of 6400 rows, about
the shape of the trainer's actor and critic passes.

    .venv/bin/python scripts/sustained_load.py --minutes 8 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch import nn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=8.0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    net = nn.Sequential(nn.Linear(96, 256), nn.Tanh(), nn.Linear(256, 256), nn.Tanh(), nn.Linear(256, 2))
    x = torch.randn(6400, 96)

    def block() -> float:
        t0 = time.perf_counter()
        for _ in range(40):
            net.zero_grad()
            net(x).square().mean().backward()
        return time.perf_counter() - t0

    block()  # warm-up
    start = time.perf_counter()
    rows: list[tuple[float, float]] = []
    while time.perf_counter() - start < 60 * args.minutes:
        rows.append((time.perf_counter() - start, block()))
    for k in range(5):
        part = rows[k * len(rows) // 5 : (k + 1) * len(rows) // 5]
        if not part:
            continue
        print(
            f"minutes {part[0][0] / 60:4.1f}-{part[-1][0] / 60:4.1f}: median block "
            f"{statistics.median(b for _, b in part):.3f} s over {len(part)} blocks"
        )
    print(f"{args.threads} threads, {len(rows)} blocks: median {statistics.median(b for _, b in rows):.3f} s")


if __name__ == "__main__":
    main()
