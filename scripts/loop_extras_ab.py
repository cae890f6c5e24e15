"""Times a training iteration with and without the bookkeeping ``train()`` does around it, in one process.

Two fresh trainers of one recipe with the same settings and seed, so they play out the same work iteration by
iteration, take turns:

- **bare**: ``Trainer.run_iteration()``, the part ``train()`` counts in ``wall_s``;
- **loop**: the same, followed by what ``train()`` does between iterations: the history row, the freeze guard,
  the TensorBoard scalars and a checkpoint every ``checkpoint_every`` iterations.

Only the counted part is timed for both, so the ratio shows whether the bookkeeping slows the iterations after
it (through threads it leaves or memory it holds). Prints each pair, both medians and the median paired ratio
(loop over bare), the first pair left out for its compilation. The settings come from a run's ``config.json``.

    OMP_NUM_THREADS=2 .venv/bin/python scripts/loop_extras_ab.py runs/probe/config.json --pairs 16
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import torch
from torch.utils.tensorboard import SummaryWriter

from dmps_verify.train import TrainArgs, Trainer, write_scalars


def bookkeeping(tr: Trainer, roll, stats: dict, writer: SummaryWriter) -> None:
    """What ``train()`` does between iterations."""
    write_scalars(writer, tr.record_iteration(roll, stats), tr.agent_steps)
    if tr.iteration % tr.args.checkpoint_every == 0:
        tr.save()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("config", help="a run's config.json")
    parser.add_argument("--pairs", type=int, default=16)
    args = parser.parse_args()
    settings = json.loads(Path(args.config).read_text())
    times: dict[str, list[float]] = {"bare": [], "loop": []}
    with tempfile.TemporaryDirectory() as bare_dir, tempfile.TemporaryDirectory() as loop_dir:
        bare = Trainer(TrainArgs(**{**settings, "out": bare_dir}))
        loop = Trainer(TrainArgs(**{**settings, "out": loop_dir}))
        bare.reset_all()
        loop.reset_all()
        writer = SummaryWriter(f"{loop_dir}/tb")
        for i in range(args.pairs):
            times["bare"].append(bare.run_iteration()[2])
            roll, stats, seconds = loop.run_iteration()
            times["loop"].append(seconds)
            bookkeeping(loop, roll, stats, writer)
            print(f"pair {i}: bare {times['bare'][-1]:.2f} s, loop {times['loop'][-1]:.2f} s", flush=True)
        writer.close()
    bare_s, loop_s = times["bare"][1:], times["loop"][1:]
    ratios = [y / x for x, y in zip(bare_s, loop_s, strict=True)]
    print(
        f"{settings['variant']}, {torch.get_num_threads()} threads: median bare {statistics.median(bare_s):.2f} s, "
        f"loop {statistics.median(loop_s):.2f} s, median paired ratio loop / bare {statistics.median(ratios):.3f} "
        f"over {len(ratios)} pairs"
    )


if __name__ == "__main__":
    main()
